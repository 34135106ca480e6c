"""Fault injection: what a user can get wrong gets one clear line, and nothing they had is lost.

Each test stands for a class of failure found by trying the library as a new user would:
non-finite values, irreproducible seeds, two runs in one folder, bad flags and files,
values that were accepted and wrong.
"""
import json
import os
import subprocess
import sys

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, OneHot, Unbounded

from cdp import CDPActor, CDPConfig, CausalDiffusionPolicy
from cdp.cli import main as cli
from cdp.data import DemoDataset
from cdp.train import LOCK, Trainer, TrainConfig

from helpers import TINY as _TINY  # noqa: E402
from helpers import one_line_error  # noqa: E402

TINY = [*_TINY, "dropout=0.1"]  # dropout on: the seed must fix it too
CFG = CDPConfig(history=8, n_valid=4, n_redundant=0, chunk=4, d_model=32, n_layers=1, cyclic_period=16)


@pytest.fixture
def data(reach_data):
    return reach_data


# -- accepted and wrong ---------------------------------------------------------------------------
@pytest.mark.parametrize("field, value", [("cyclic_period", 8.5), ("clip_sample", "no"), ("history_noise", float("nan")),
                                          ("dropout", float("inf")), ("history", True), ("prediction_type", 1)])
def test_config_refuses_wrong_types(field, value):
    with pytest.raises(ValueError, match=f"CDPConfig.{field}:"):
        CDPConfig(**{field: value})


@pytest.mark.parametrize("field, value", [("steps", 0), ("lr", float("nan")), ("bf16", "yes"), ("batch_size", 2.5),
                                          ("betas", (0.9,)), ("ema_max", 2.0), ("seed", -1)])
def test_train_config_refuses_wrong_values(field, value):
    with pytest.raises(ValueError, match=f"TrainConfig.{field}:"):
        TrainConfig(**{field: value})


@pytest.mark.parametrize("spec, needle", [
    (Unbounded(shape=(2, 4)), "shape (2, 4)"), (Unbounded(shape=()), "shape ()"),
    (OneHot(4), "OneHot"), (Categorical(3), "Categorical"),
    (Bounded(torch.tensor([0.0, 1.0]), torch.tensor([1.0, 0.0]), shape=(2,)), "low > high in action dim(s) [1]")])
def test_from_specs_refuses_what_is_not_a_continuous_vector(spec, needle):
    obs = Composite(observation=Unbounded(shape=(2, 5)))
    with pytest.raises(ValueError, match="action spec") as err:
        CausalDiffusionPolicy.from_specs(obs, spec, CFG)
    assert needle in str(err.value)
    # A batched env's specs are fine: the batch dims come first.
    batched = Composite(observation=Unbounded(shape=(3, 2, 5)), shape=(3,))
    assert CausalDiffusionPolicy.from_specs(batched, Bounded(-1, 1, shape=(3, 4)), CFG).action_dim == 4


# -- no silent NaN ---------------------------------------------------------------------------------
def _actor_and_state(B=3):
    policy = CausalDiffusionPolicy.from_specs(Composite(observation=Unbounded(shape=(2, 5))), Bounded(-1, 1, shape=(3,)),
                                              CFG, seed=0).eval()
    actor = CDPActor(policy)
    td = actor.make_tensordict_primer().primers.zero().expand(B).clone()
    td.update({"observation": torch.randn(B, 2, 5), "is_init": torch.ones(B, 1, dtype=torch.bool)})
    return actor, td


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_a_non_finite_observation_is_refused_before_any_state_is_written(bad):
    actor, td = _actor_and_state()
    td["observation"][1, -1, 2] = bad
    before = td.clone()
    with pytest.raises(FloatingPointError, match="observation 'observation' of env 1 is not finite"):
        actor(td)
    assert "action" not in td.keys()
    for key in before.keys(True, True):  # the tensordict is as it was, NaN and all
        torch.testing.assert_close(td[key], before[key], rtol=0, atol=0, equal_nan=True)
    # The same envs with finite observations act, and finite actions.
    td["observation"][1, -1, 2] = 0.0
    assert torch.isfinite(actor(td)["action"]).all()


def test_non_finite_weights_never_reach_the_history_or_the_cache():
    actor, td = _actor_and_state()
    before = td.clone()
    with torch.no_grad():
        next(actor.policy.sampler.parameters()).fill_(float("nan"))
    with pytest.raises(FloatingPointError, match=r"non-finite actions for env\(s\) \[0, 1, 2\]"):
        actor(td)
    assert "action" not in td.keys()
    for key in before.keys(True, True):  # the state the actor read, untouched
        torch.testing.assert_close(td[key], before[key], rtol=0, atol=0)


def test_training_stops_at_the_first_non_finite_loss_and_keeps_the_last_checkpoint(data, tmp_path):
    ds = DemoDataset.load(data)
    tcfg = TrainConfig(steps=6, batch_size=8, warmup_steps=1, checkpoint_every=2, log_every=1)
    policy = CausalDiffusionPolicy.from_specs(Composite(observation=Unbounded(shape=(2, 39))), Unbounded(shape=(4,)),
                                              CFG, seed=0)
    Trainer(policy, ds, tcfg, tmp_path, progress=False).fit(steps=2)
    ckpt = tmp_path / "checkpoint.pt"
    saved = ckpt.read_bytes()
    poisoned = DemoDataset(ds.frames.clone(), ds.meta)
    poisoned.frames["observation"][:] = float("nan")
    policy2 = CausalDiffusionPolicy.from_specs(Composite(observation=Unbounded(shape=(2, 39))), Unbounded(shape=(4,)),
                                               CFG, seed=0)
    trainer = Trainer(policy2, poisoned, tcfg, tmp_path, progress=False).resume()
    with pytest.raises(FloatingPointError, match=r"training loss is nan at step 3.*checkpoint .* is kept"):
        trainer.fit()
    assert trainer.step == 2 and ckpt.read_bytes() == saved
    assert all(torch.isfinite(p).all() for p in trainer.policy.parameters())
    assert not (tmp_path / LOCK).exists()  # the lock went with the failed run


# -- reproducible seeds ----------------------------------------------------------------------------
def test_two_cli_runs_with_one_seed_are_bitwise_identical(data, tmp_path):
    def run(name, seed):
        out = tmp_path / name
        assert cli(["train", "--data", str(data), "--out", str(out), "--steps", "3", "--eval-episodes", "0",
                    "--quiet", "--set", *TINY, f"seed={seed}"]) == 0
        return torch.load(out / "checkpoint.pt", weights_only=True)

    a, b, c = run("a", 3), run("b", 3), run("c", 4)
    for key in a["model"]["state_dict"]:
        assert torch.equal(a["model"]["state_dict"][key], b["model"]["state_dict"][key]), key
    assert any(not torch.equal(a["model"]["state_dict"][k], c["model"]["state_dict"][k]) for k in a["model"]["state_dict"])


# -- one run per folder ----------------------------------------------------------------------------
def _train(data, out, *extra):
    return ["train", "--data", str(data), "--out", str(out), "--eval-episodes", "0", "--quiet", "--set", *TINY, *extra]


def test_a_folder_holds_one_run_and_a_resume_logs_each_step_once(data, tmp_path, capsys):
    out = tmp_path / "run"
    assert cli(_train(data, out, "--steps", "4")) == 0
    ckpt_bytes = (out / "checkpoint.pt").read_bytes()
    one_line_error(capsys, _train(data, out, "--steps", "4"), "holds another run", "--overwrite", "--resume")
    assert (out / "checkpoint.pt").read_bytes() == ckpt_bytes
    # A run killed after logging steps 5 and 6 but before its checkpoint at 6:
    loss_csv = next(out.rglob("scalars/train/loss.csv"))
    with open(loss_csv, "a") as f:
        f.write("5,0.5\n6,0.5\n")
    assert cli(_train(data, out, "--steps", "8", "--resume")) == 0
    steps = [int(line.split(",")[0]) for line in loss_csv.read_text().split()]
    assert steps == list(range(1, 9))
    # --overwrite replaces the run, logs and all.
    assert cli(_train(data, out, "--steps", "2", "--overwrite")) == 0
    assert [int(line.split(",")[0]) for line in loss_csv.read_text().split()] == [1, 2]
    # A folder with a user's file is never a run folder.
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    one_line_error(capsys, _train(data, tmp_path / "mine", "--steps", "2", "--overwrite"), "notes.txt")
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"


def test_a_live_run_locks_its_folder_and_a_dead_one_does_not(data, tmp_path, capsys):
    from cdp.folders import _start_time

    out = tmp_path / "run"
    out.mkdir()
    host = os.uname().nodename
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        lock = {"pid": live.pid, "host": host, "started": _start_time(live.pid), "since": "2026-01-01T00:00:00"}
        (out / LOCK).write_text(json.dumps(lock))
        one_line_error(capsys, _train(data, out, "--steps", "2"), "in use by another cdp process", str(live.pid))
        # The same pid, another start time: the system reused the pid of a dead run, which is not the owner.
        (out / LOCK).write_text(json.dumps({**lock, "started": "1"}))
        assert cli(_train(data, out, "--steps", "2")) == 0
    finally:
        live.kill()
        live.wait()
    assert (out / "checkpoint.pt").is_file() and not (out / LOCK).exists()
    # A lock that cannot be read: one line naming the file and how to clear it, never "process 0".
    for text in ("12 some-host 2026", "", '{"pid": 0}'):
        (out / LOCK).write_text(text)
        one_line_error(capsys, _train(data, out, "--steps", "2", "--overwrite"), str(out / LOCK), "delete")
    (out / LOCK).unlink()


# -- one-line errors, checked before the work ---------------------------------------------------------
def test_counts_devices_loggers_and_outputs_are_checked_first(data, tmp_path, capsys, monkeypatch):
    one_line_error(capsys, _train(data, tmp_path / "r", "--steps", "0"), "--steps must be at least 1")
    one_line_error(capsys, ["collect", "--env", "metaworld/reach", "--episodes", "0", "--out", str(tmp_path / "d")],
                   "--episodes must be at least 1")
    a_file = tmp_path / "a_file"
    a_file.write_text("user data")
    one_line_error(capsys, _train(data, a_file, "--steps", "2"), "is a file")
    one_line_error(capsys, ["collect", "--env", "metaworld/reach", "--episodes", "1", "--out", str(a_file)], "is a file")
    one_line_error(capsys, ["collect", "--env", "metaworld/reach", "--episodes", "1", "--out", str(a_file / "sub")],
                   "cannot write there")
    assert a_file.read_text() == "user data"
    one_line_error(capsys, _train(data, tmp_path / "r", "--steps", "2", "--device", "cuda:99"), "--device cuda:99")
    one_line_error(capsys, _train(data, tmp_path / "r", "--steps", "2", "--device", "gpu0"), "not a torch device")
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name in ("tensorboard", "wandb") else real(name, *a))
    one_line_error(capsys, _train(data, tmp_path / "r", "--steps", "2", "--logger", "tensorboard"),
                   "pip install 'cdp[tensorboard]'")
    one_line_error(capsys, _train(data, tmp_path / "r", "--steps", "2", "--logger", "wandb"), "pip install 'cdp[wandb]'")
    monkeypatch.setattr(importlib.util, "find_spec", real)
    assert not (tmp_path / "r" / "checkpoint.pt").exists()


def test_evaluation_needs_at_least_one_episode(data, tmp_path, capsys):
    assert cli(_train(data, tmp_path / "r", "--steps", "2")) == 0
    one_line_error(capsys, ["eval", "--checkpoint", str(tmp_path / "r" / "checkpoint.pt"), "--episodes", "0"],
                   "--episodes must be at least 1")
    from cdp.evaluate import evaluate

    with pytest.raises(ValueError, match="episodes must be a positive integer"):
        evaluate(CausalDiffusionPolicy.load(tmp_path / "r" / "checkpoint.pt"), "metaworld/reach", episodes=0)


def test_tensorboard_logger_writes_events(data, tmp_path):
    assert cli(_train(data, tmp_path / "tb", "--steps", "2", "--logger", "tensorboard")) == 0
    assert list((tmp_path / "tb").rglob("events.out.tfevents.*"))


# -- messages that help and never advise anything unsafe ----------------------------------------------
def test_bad_checkpoints_get_messages_that_name_the_file_and_the_fault(data, tmp_path, capsys):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(os.urandom(4096))
    line = one_line_error(capsys, ["eval", "--checkpoint", str(junk)], str(junk))
    assert "weights_only" not in line
    evil = tmp_path / "evil.pt"

    class Boom:
        def __reduce__(self):
            return (os.system, (f"touch {tmp_path / 'pwned'}",))

    torch.save({"x": Boom()}, evil)
    line = one_line_error(capsys, ["eval", "--checkpoint", str(evil)], str(evil), "never loads one that could run code")
    assert "weights_only" not in line and not (tmp_path / "pwned").exists()
    # A state dict that does not fit names the key and both sizes.
    assert cli(_train(data, tmp_path / "r", "--steps", "2")) == 0
    payload = torch.load(tmp_path / "r" / "checkpoint.pt", weights_only=True)["policy"]
    key = next(k for k, v in payload["state_dict"].items() if v.dim() == 2)
    payload["state_dict"][key] = torch.zeros(3, 3)
    torch.save(payload, tmp_path / "bent.pt")
    with pytest.raises(ValueError, match=rf"{key}: file \(3, 3\), policy \("):
        CausalDiffusionPolicy.load(tmp_path / "bent.pt")


def test_a_dataset_missing_a_field_is_named(data, tmp_path, capsys):
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(data, broken)
    meta = json.loads((broken / "meta.json").read_text())
    del meta["obs_shapes"]
    (broken / "meta.json").write_text(json.dumps(meta))
    one_line_error(capsys, _train(broken, tmp_path / "r", "--steps", "2"), "meta.json", "obs_shapes")
