"""Training and the CLI: end to end, exact resume, two-process DDP, clear CLI errors."""
import json
import os
import re
import subprocess
import sys

import pytest
import torch
from tensordict import TensorDict

from cdp import CDPConfig, CausalDiffusionPolicy
from cdp.cli import main as cli
from cdp.data import DemoDataset
from cdp.train import Trainer, TrainConfig

from helpers import TINY  # noqa: E402


def test_collect_train_checkpoint_eval_through_the_cli(reach_data, tmp_path, capsys):
    run = tmp_path / "run"
    assert cli(["train", "--env", "metaworld/reach", "--obs", "state", "--data", str(reach_data), "--out", str(run),
                "--steps", "4", "--eval-episodes", "1", "--quiet", "--set", *TINY]) == 0
    ckpt = run / "checkpoint.pt"
    assert ckpt.is_file()
    policy = CausalDiffusionPolicy.load(ckpt)
    assert policy.config.history == 8 and policy.config.d_model == 32
    csv = list(run.rglob("*.csv"))
    assert any("train_loss" in p.name or "loss" in p.name for p in csv), f"CSV logs: {csv}"
    assert cli(["eval", "--checkpoint", str(ckpt), "--episodes", "2", "--max-steps", "20", "--quiet",
                "--json", str(tmp_path / "e.json"), "--noise", "0", "0.1"]) == 0
    report = json.loads((tmp_path / "e.json").read_text())
    assert [r["noise"] for r in report["results"]] == [0.0, 0.1]
    assert all(r["episodes"] == 2 and 0 <= r["success_rate"] <= 1 for r in report["results"])
    printed = capsys.readouterr().out
    assert "| metaworld/reach | state | 0.1 | none | 2 |" in printed
    # The DP baseline is the same code path with history 0 (env and obs taken from the dataset).
    assert cli(["train", "--data", str(reach_data), "--out", str(tmp_path / "dp"),
                "--policy", "dp", "--steps", "2", "--eval-episodes", "0", "--quiet", "--set", *TINY]) == 0
    assert CausalDiffusionPolicy.load(tmp_path / "dp" / "checkpoint.pt").config.history == 0


def test_eval_optimize_runs_the_same_policy_and_records_it(reach_data, tmp_path, capsys, monkeypatch):
    run = tmp_path / "run"
    assert cli(["train", "--data", str(reach_data), "--out", str(run), "--steps", "3", "--eval-episodes", "0",
                "--quiet", "--set", *TINY]) == 0
    reports = {}
    for name, extra in (("eager", []), ("compiled", ["--optimize", "float32"])):
        if name == "compiled":  # a cap on MKL's ISA is recorded (MKL, started by the training above, keeps its own)
            monkeypatch.setenv("MKL_ENABLE_INSTRUCTIONS", "AVX2")
        # Two envs: a ParallelEnv pickles its env makers for the workers, which must not carry the compiled policy.
        assert cli(["eval", "--checkpoint", str(run / "checkpoint.pt"), "--episodes", "2", "--max-steps", "15",
                    "--num-envs", "2", "--quiet", "--device", "cpu", "--json", str(tmp_path / f"{name}.json"),
                    *extra]) == 0
        reports[name] = json.loads((tmp_path / f"{name}.json").read_text())
    assert reports["eager"]["ran"]["optimize"] is None and reports["compiled"]["ran"]["optimize"] == "float32"
    assert all(r["ran"]["device"] == "cpu" and r["ran"]["compute_dtype"] == "float32" for r in reports.values())
    assert all(r["ran"]["cpu_kernels"] == torch.backends.cpu.get_cpu_capability() for r in reports.values())
    assert reports["compiled"]["ran"]["kernel_caps"].get("MKL_ENABLE_INSTRUCTIONS") == "AVX2"
    assert "MKL_ENABLE_INSTRUCTIONS" not in reports["eager"]["ran"]["kernel_caps"]
    assert "float32 compiled" in capsys.readouterr().out
    # Same seed, same weights: the compiled step differs only in rounding, so the episodes match.
    eager, compiled = reports["eager"]["results"][0], reports["compiled"]["results"][0]
    assert compiled["mean_length"] == eager["mean_length"]
    assert abs(compiled["mean_return"] - eager["mean_return"]) <= 1e-3 * max(1.0, abs(eager["mean_return"]))
    with pytest.raises(SystemExit):   # argparse refuses a dtype it does not offer
        cli(["eval", "--checkpoint", str(run / "checkpoint.pt"), "--optimize", "float16"])


def test_every_cli_argument_says_what_it_is_for():
    import argparse

    from cdp.cli import _parser

    commands = next(a for a in _parser()._actions if isinstance(a, argparse._SubParsersAction)).choices
    silent = [f"cdp {name} {'/'.join(a.option_strings)}" for name, sub in commands.items() for a in sub._actions
              if not isinstance(a, argparse._HelpAction) and not a.help]
    assert not silent, f"arguments without help: {silent}"


def _trainer(data, out, steps, seed=0):
    ds = DemoDataset.load(data)
    cfg = CDPConfig(history=8, n_valid=4, n_redundant=0, chunk=4, d_model=32, n_layers=1, cyclic_period=16, dropout=0.1)
    from cdp.cli import _build_policy
    torch.manual_seed(123)  # the same initial weights for every run
    policy = _build_policy(ds, cfg.to_dict(), "cdp")
    tcfg = TrainConfig(steps=steps, batch_size=8, warmup_steps=3, log_every=1, checkpoint_every=1000, seed=seed)
    return Trainer(policy, ds, tcfg, out, progress=False)


def test_resume_gives_the_losses_of_an_uninterrupted_run(reach_data, tmp_path):
    full = _trainer(reach_data, tmp_path / "full", steps=10)
    full.fit()
    first = _trainer(reach_data, tmp_path / "cut", steps=10)
    first.fit(steps=4)
    assert (tmp_path / "cut" / "checkpoint.pt").exists()
    resumed = _trainer(reach_data, tmp_path / "cut", steps=10).resume()
    assert resumed.step == 4
    # The checkpoint keeps what the steps so far cost, and the resumed run adds its own to it.
    assert resumed.train_seconds == first.train_seconds > 0
    resumed.fit()
    assert resumed.train_seconds > first.train_seconds
    torch.testing.assert_close(torch.tensor(resumed.history), torch.tensor(full.history[4:]), atol=1e-6, rtol=0)
    for a, b in zip(resumed.ema.model.parameters(), full.ema.model.parameters()):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=0)
    # A different seed gives other losses: the check above could have failed.
    other = _trainer(reach_data, tmp_path / "other", steps=10, seed=1)
    other.fit()
    assert (torch.tensor(other.history) - torch.tensor(full.history)).abs().max() > 1e-4


@pytest.mark.slow
def test_two_processes_under_torchrun_end_with_identical_weights(reach_data, tmp_path):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29517",
           "-m", "cdp", "train", "--env", "metaworld/reach", "--data", str(reach_data), "--out", str(tmp_path / "ddp"),
           "--steps", "3", "--eval-episodes", "0", "--quiet", "--logger", "none", "--set", *TINY]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    # The two ranks print at the same moment, so their lines may interleave: match, don't split lines.
    found = sorted(re.findall(r"rank (\d): weights checksum ([-+.\de]+) ([-+.\de]+)", proc.stdout))
    assert [r for r, *_ in found] == ["0", "1"], proc.stdout[-2000:]
    assert found[0][1:] == found[1][1:]
    assert (tmp_path / "ddp" / "checkpoint.pt").exists()


def _run_cli(*args):
    return subprocess.run([sys.executable, "-m", "cdp.cli", *args], capture_output=True, text=True, timeout=300)


def _in_process(capsys):
    """``_run_cli`` in this process (each subprocess spends ~12 s importing on CI's CPUs): an exception that
    escaped ``main`` would fail the test here as its traceback fails it there."""
    def run(*args):
        capsys.readouterr()
        code = cli(list(args))
        out = capsys.readouterr()
        return subprocess.CompletedProcess(args, code, out.out, out.err)
    return run


def _assert_one_line_error(proc, *needles):
    assert proc.returncode != 0
    err = proc.stderr.strip().splitlines()
    assert "Traceback" not in proc.stderr, proc.stderr
    assert len([l for l in err if l.startswith("cdp: error:")]) == 1, proc.stderr
    for needle in needles:
        assert needle in proc.stderr, proc.stderr


def test_cli_errors_are_one_clear_line(reach_data, tmp_path, capsys):
    # The first through ``python -m cdp.cli``, as a user runs it; the rest in this process.
    _assert_one_line_error(_run_cli("train", "--env", "metaworld/reach", "--data", str(tmp_path / "nope"), "--out",
                                    str(tmp_path / "r")), "no such dataset folder", "nope")
    run = _in_process(capsys)
    _assert_one_line_error(run("train", "--env", "metaworld/fly", "--data", str(reach_data), "--out",
                               str(tmp_path / "r")), "unknown env 'metaworld/fly'")
    _assert_one_line_error(run("train", "--preset", "moonwalk", "--data", str(reach_data), "--out",
                               str(tmp_path / "r")), "unknown preset 'moonwalk'")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00garbage")
    _assert_one_line_error(run("eval", "--checkpoint", str(bad)), "bad.pt is not a readable cdp checkpoint")
    # A dataset whose actions do not fit the env.
    n = 12
    frames = TensorDict(observation=torch.randn(n, 39), action=torch.randn(n, 3), episode=torch.zeros(n, dtype=torch.long),
                        step=torch.arange(n), success=torch.ones(n, 1, dtype=torch.bool), batch_size=[n])
    DemoDataset(frames, {"env": "metaworld/reach", "obs": "state", "obs_keys": ["observation"]}).save(tmp_path / "a3")
    _assert_one_line_error(run("train", "--env", "metaworld/reach", "--data", str(tmp_path / "a3"), "--out",
                               str(tmp_path / "r")), "3-d actions", "acts in 4")


def test_image_task_logs_a_rollout_video(tmp_path):
    data = tmp_path / "px"
    assert cli(["collect", "--env", "metaworld/reach", "--obs", "pixels", "--episodes", "1", "--max-steps", "60",
                "--image-size", "32", "--out", str(data), "--quiet"]) == 0
    run = tmp_path / "run"
    assert cli(["train", "--env", "metaworld/reach", "--obs", "pixels", "--data", str(data), "--out", str(run),
                "--steps", "2", "--eval-episodes", "1", "--quiet", "--set", *TINY]) == 0
    videos = [p for p in run.rglob("*") if p.is_file() and "rollout" in p.name]
    assert videos, [str(p) for p in run.rglob("*")]
    video = torch.load(videos[0], weights_only=True) if videos[0].suffix == ".pt" else None
    if video is not None:
        assert video.dim() == 5 and video.shape[2] == 3 and video.shape[-1] == 32


def _loss_and_grads(policy, batch, loss_fn=None, bf16=False):
    policy.zero_grad(set_to_none=True)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        loss = (loss_fn or policy.loss)(batch, generator=torch.Generator().manual_seed(0))["loss"]
    loss.backward()
    return loss.detach(), torch.cat([p.grad.flatten() for p in policy.parameters() if p.grad is not None])


def test_bf16_autocast_and_compiled_loss_track_float32():
    """``TrainConfig(bf16=True)`` and ``compile=True`` train the same model: loss and gradient of float32.

    bf16 runs CTA/VACA attention in float32 on a CPU, the compiled loss uses the one-exp Mish.
    """
    from torchrl.data import Composite, Unbounded

    from helpers import window_batch

    cfg = CDPConfig(history=8, chunk=4, n_valid=4, n_redundant=2, d_model=32, n_layers=1, n_heads=4,
                    cyclic_period=16, dropout=0.0)
    torch.manual_seed(0)
    policy = CausalDiffusionPolicy.from_specs(Composite(observation=Unbounded(shape=(2, 5))), Unbounded(shape=(3,)),
                                              cfg)
    batch = window_batch(cfg, {"observation": (5,)}, 3, 16, generator=torch.Generator().manual_seed(0))
    loss32, g32 = _loss_and_grads(policy, batch)
    loss16, g16 = _loss_and_grads(policy, batch, bf16=True)
    assert abs(loss16 - loss32) < 0.01 * loss32
    # another batch gives a gradient at cosine 0.96; bfloat16 rounding alone stays above 0.9999
    assert torch.nn.functional.cosine_similarity(g16, g32, dim=0) > 0.9995
    lossc, gc = _loss_and_grads(policy, batch, loss_fn=torch.compile(policy.loss))
    torch.testing.assert_close(lossc, loss32, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(gc, g32, rtol=1e-3, atol=1e-5)
