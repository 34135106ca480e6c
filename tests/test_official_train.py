"""The paper's metric in cdp's tools, any TorchRL actor in ``evaluate``, and the official CDP3 / DP3 driven from
cdp's data and envs (benchmarks/_official.py, official_train.py).

The official code is never part of this repository: the tests that run it import it from the folder named by
``CDP_OFFICIAL`` (the folder holding its ``diffusion_policy`` package, e.g. a snapshot of
GaavaMa/Causal-Diffusion-Policy) and are skipped, saying so, where none is given.
"""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

from cdp.cli import main as cli
from cdp.data import DemoDataset
from cdp.evaluate import evaluate
from cdp.policy import read_checkpoint
from cdp.train import top_k_mean

from helpers import TINY  # noqa: E402

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
OFFICIAL = os.environ.get("CDP_OFFICIAL")
needs_official = pytest.mark.skipif(
    not OFFICIAL or not (Path(OFFICIAL) / "diffusion_policy" / "policy" / "cdp3.py").is_file(),
    reason="set CDP_OFFICIAL to a folder of the official CDP code (its diffusion_policy package) to run the "
           "official policies")


@pytest.fixture
def bench(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCH))
    import _official

    return _official


def tiny_dataset(lengths=(5, 3), points=6, state=4, action=3) -> DemoDataset:
    n = sum(lengths)
    episode = torch.cat([torch.full((k,), e) for e, k in enumerate(lengths)])
    step = torch.cat([torch.arange(k) for k in lengths])
    frames = TensorDict(point_cloud=torch.randn(n, points, 3), agent_pos=torch.randn(n, state),
                        action=torch.randn(n, action), episode=episode, step=step,
                        success=torch.zeros(n, dtype=torch.bool), batch_size=[n])
    return DemoDataset(frames, {"obs_keys": ["point_cloud", "agent_pos"]})


# -- the paper's metric in cdp train / cdp eval ------------------------------------------------------------
def test_top_k_mean_is_the_final_evaluation_and_the_mean_of_the_best_k():
    evals = [{"step": s, "success_rate": r} for s, r in ((300, 0.5), (100, 0.9), (200, 0.1), (400, 0.3))]
    out = top_k_mean(evals, k=2)
    assert out["final"] == 0.3  # the latest step's, whatever the list's order
    assert out["top_k_mean"] == pytest.approx(0.7) and out["best_step"] == 100 and out["evaluations"] == 4
    assert top_k_mean(evals, k=10)["k"] == 4  # fewer evaluations than k: all of them
    with pytest.raises(ValueError, match="k must be a positive integer"):
        top_k_mean(evals, k=0)
    with pytest.raises(ValueError, match="no evaluation records 'success_rate'"):
        top_k_mean([{"step": 1}])


def test_train_eval_every_records_each_evaluation_in_the_checkpoint_and_eval_reports_the_top_k(
        reach_data, tmp_path, capsys):
    run = tmp_path / "run"
    assert cli(["train", "--data", str(reach_data), "--out", str(run), "--steps", "6", "--eval-every", "2",
                "--eval-episodes", "1", "--quiet", "--set", *TINY]) == 0
    ckpt = read_checkpoint(run / "checkpoint.pt")
    assert [e["step"] for e in ckpt["evals"]] == [2, 4, 6]
    assert all(0 <= e["success_rate"] <= 1 and e["episodes"] == 1 for e in ckpt["evals"])
    # the logger has them too, one row an evaluation
    logged = [p for p in run.rglob("*.csv") if "success_rate" in p.name]
    assert logged and len(logged[0].read_text().strip().splitlines()) == 3
    # a resumed run keeps the evaluations it made and adds the new ones
    assert cli(["train", "--data", str(reach_data), "--out", str(run), "--steps", "8", "--resume",
                "--eval-episodes", "1", "--quiet", "--set", *TINY]) == 0
    assert [e["step"] for e in read_checkpoint(run / "checkpoint.pt")["evals"]] == [2, 4, 6, 8]
    capsys.readouterr()
    assert cli(["eval", "--checkpoint", str(run / "checkpoint.pt"), "--episodes", "1", "--max-steps", "5",
                "--top-k", "2", "--quiet", "--json", str(tmp_path / "e.json")]) == 0
    printed = capsys.readouterr().out
    evals = read_checkpoint(run / "checkpoint.pt")["evals"]
    best = sorted((e["success_rate"] for e in evals), reverse=True)[:2]
    assert f"mean of the top 2 {sum(best) / 2:.0%}" in printed and f"final {evals[-1]['success_rate']:.0%}" in printed
    during = json.loads((tmp_path / "e.json").read_text())["training_evals"]
    assert during["k"] == 2 and during["evaluations"] == 4 and during["top_k_mean"] == pytest.approx(sum(best) / 2)


def test_eval_every_without_evaluation_episodes_is_refused(reach_data, tmp_path, capsys):
    assert cli(["train", "--data", str(reach_data), "--out", str(tmp_path / "r"), "--steps", "2", "--eval-every", "1",
                "--eval-episodes", "0", "--quiet", "--set", *TINY]) == 2
    assert "--eval-every evaluates with --eval-episodes" in capsys.readouterr().err
    assert cli(["train", "--data", str(reach_data), "--out", str(tmp_path / "r2"), "--steps", "2", "--eval-every",
                "0", "--quiet", "--set", *TINY]) == 2
    assert "--eval-every must be at least 1" in capsys.readouterr().err


def test_a_flag_and_set_giving_one_setting_two_values_is_refused(reach_data, tmp_path, capsys):
    for flag, value, pair in (("--eval-every", "2", "eval_every=3"), ("--steps", "4", "steps=5")):
        out = tmp_path / flag.strip("-")
        assert cli(["train", "--data", str(reach_data), "--out", str(out), flag, value, "--eval-episodes", "1",
                    "--quiet", "--set", *TINY, pair]) == 2
        key = pair.split("=")[0]
        assert f"{flag} {value} and --set {pair} ask for two values of {key}" in capsys.readouterr().err
        assert not out.exists()  # refused before anything was written
    # the same value twice is one request, not a conflict
    assert cli(["train", "--data", str(reach_data), "--out", str(tmp_path / "same"), "--steps", "2", "--eval-episodes",
                "0", "--quiet", "--set", *TINY, "steps=2"]) == 0


# -- evaluate() runs any TorchRL actor ---------------------------------------------------------------------
class ReplayFirstFrame(TensorDictModuleBase):
    """An actor that is no CDP policy: the action is a fixed function of the oldest stacked frame's state."""
    in_keys, out_keys = ["observation"], ["action"]

    def __init__(self, obs_frames):
        super().__init__()
        self.obs_frames, self.seen = obs_frames, []

    def forward(self, td):
        self.seen.append(td.get("observation").shape[-2])
        td.set("action", torch.tanh(td.get("observation")[..., 0, :4]))
        return td


def test_evaluate_runs_an_actor_that_is_not_a_cdp_policy_on_the_frames_it_asks_for():
    actor = ReplayFirstFrame(obs_frames=3)
    out = evaluate(actor, "metaworld/reach", "state", episodes=2, max_steps=5, seed=7)
    assert out["episodes"] == 2 and len(out["successes"]) == 2
    assert set(actor.seen) == {3}  # the env stacked the frames the actor said it reads
    again = evaluate(ReplayFirstFrame(obs_frames=3), "metaworld/reach", "state", episodes=2, max_steps=5, seed=7)
    assert again["mean_return"] == out["mean_return"]  # a deterministic actor, one seed: one evaluation
    with pytest.raises(ValueError, match="ReplayFirstFrame is not a CausalDiffusionPolicy.*obs_frames"):
        evaluate(ReplayFirstFrame(obs_frames=0), "metaworld/reach", "state", episodes=1, max_steps=5)
    with pytest.raises(ValueError, match="use_cache=False is for a CausalDiffusionPolicy.*ReplayFirstFrame runs as it is"):
        evaluate(ReplayFirstFrame(obs_frames=3), "metaworld/reach", "state", episodes=1, max_steps=5, use_cache=False)


# -- the official batch format -----------------------------------------------------------------------------
def test_official_batches_cut_windows_as_its_sampler_does(bench):
    ds = tiny_dataset(lengths=(5, 3))
    batches = bench.OfficialBatches(ds, horizon=4, n_obs_steps=2, n_action_steps=2, seed=0)
    # every start from -(To - 1) to length - horizon + (Ta - 1): 5 - 4 + 1 + 1 + 1 = 4 and 3 - 4 + 1 + 1 + 1 = 2
    assert len(batches) == 4 + 2
    w = batches.window(4)  # the second episode's first window: one frame of padding before it
    assert int(w["sample_start_idx"]) == 1 and int(w["buffer_start_idx"]) == 5
    pc = ds.frames.get("point_cloud")
    assert torch.equal(w["obs"]["point_cloud"][0], pc[5]) and torch.equal(w["obs"]["point_cloud"][1:], pc[5:8])
    last = batches.window(5)  # its last: starts at its frame 0 and runs one frame past its end
    assert torch.equal(last["action"][:3], ds.frames.get("action")[5:8])
    assert torch.equal(last["action"][3], ds.frames.get("action")[7])
    b = batches.sample(7)
    assert b["obs"]["point_cloud"].shape == (7, 4, 6, 3) and b["obs"]["agent_pos"].shape == (7, 4, 4)
    assert b["action"].shape == (7, 4, 3) and b["sample_start_idx"].shape == (7,)
    with pytest.raises(KeyError, match="no \\['point_cloud'\\]"):
        frames = ds.frames.exclude("point_cloud")
        bench.OfficialBatches(DemoDataset(frames, {"obs_keys": ["agent_pos"]}), 4, 2, 2)


@needs_official
def test_official_batches_equal_the_official_sampler_window_for_window(bench):
    numba = pytest.importorskip("numba", reason="the official SequenceSampler compiles its index with numba")
    del numba
    bench.load_official(OFFICIAL)
    from diffusion_policy.common.replay_buffer import ReplayBuffer
    from diffusion_policy.common.sampler import SequenceSampler, create_indices

    ds = tiny_dataset(lengths=(9, 4, 7))
    buffer = ReplayBuffer.create_empty_numpy()
    start = 0
    for n in (9, 4, 7):
        buffer.add_episode({"point_cloud": ds.frames.get("point_cloud")[start:start + n].numpy(),
                            "state": ds.frames.get("agent_pos")[start:start + n].numpy(),
                            "action": ds.frames.get("action")[start:start + n].numpy()})
        start += n
    for horizon, To, Ta in ((8, 4, 4), (12, 8, 4), (4, 2, 2)):
        theirs = SequenceSampler(buffer, sequence_length=horizon, pad_before=To - 1, pad_after=Ta - 1)
        ours = bench.OfficialBatches(ds, horizon, To, Ta)
        import numpy as np

        assert np.array_equal(ours.indices, create_indices(buffer.episode_ends[:], horizon, np.ones(3, dtype=bool),
                                                           To - 1, Ta - 1))
        for i in range(len(theirs)):
            t, o = theirs.sample_sequence(i), ours.window(i)
            assert np.array_equal(t["point_cloud"], o["obs"]["point_cloud"].numpy())
            assert np.array_equal(t["state"], o["obs"]["agent_pos"].numpy())
            assert np.array_equal(t["action"], o["action"].numpy())
            assert int(t["sample_start_idx"]) == int(o["sample_start_idx"])
            assert int(t["buffer_start_idx"]) == int(o["buffer_start_idx"])


@needs_official
def test_cdp_zarr_is_read_by_the_official_replay_buffer(bench, tmp_path):
    bench.load_official(OFFICIAL)
    zarr = pytest.importorskip("zarr")
    if int(zarr.__version__.split(".")[0]) >= 3:
        pytest.skip(f"the official ReplayBuffer is written against zarr 2's API (zarr {zarr.__version__} here)")
    from diffusion_policy.common.replay_buffer import ReplayBuffer

    from cdp.data import to_zarr

    ds = tiny_dataset()
    path = to_zarr(ds, tmp_path / "d.zarr", key_map={"agent_pos": "state"})
    buffer = ReplayBuffer.copy_from_path(str(path), keys=["state", "action", "point_cloud"])
    assert list(buffer.episode_ends[:]) == [5, 8]
    assert torch.equal(torch.from_numpy(buffer["state"][:]), ds.frames.get("agent_pos"))


# -- the official policies on cdp's data and envs ---------------------------------------------------------
@needs_official
@pytest.mark.parametrize("kind", ["cdp3", "dp3"])
def test_official_loss_on_our_batches_is_finite_and_falls(bench, kind):
    off = bench.load_official(OFFICIAL)
    torch.manual_seed(0)
    ds = tiny_dataset(lengths=(12, 10), points=16)
    st = bench.official_settings(kind, n_obs_steps=2, n_action_steps=2, width=32, layers=1, down_dims=(16, 32, 64),
                                 lr=3e-3, warmup=2)
    if kind == "cdp3":
        st["scheduler"]["num_train_timesteps"] = st["policy"]["num_inference_steps"] = 10
    trainer = bench.OfficialTrainer(off, st, ds, steps=20, batch_size=16, seed=0)
    trainer.fit(20)
    losses = trainer.losses
    assert all(torch.isfinite(torch.tensor(losses)))
    assert sum(losses[-5:]) / 5 < sum(losses[:5]) / 5, losses


@needs_official
def test_official_training_resumes_bit_for_bit(bench, tmp_path):
    off = bench.load_official(OFFICIAL)
    ds = tiny_dataset(lengths=(12, 10), points=16)
    st = bench.official_settings("cdp3", n_obs_steps=2, n_action_steps=2, width=32, layers=1, lr=1e-3, warmup=2)
    st["scheduler"]["num_train_timesteps"] = st["policy"]["num_inference_steps"] = 10
    straight = bench.OfficialTrainer(off, st, ds, steps=8, batch_size=4, seed=1).fit(8)
    cut = bench.OfficialTrainer(off, st, ds, steps=8, batch_size=4, seed=1).fit(3)
    cut.save(tmp_path / "c.pt")
    resumed = bench.OfficialTrainer(off, st, ds, steps=8, batch_size=4, seed=9).resume(tmp_path / "c.pt").fit(5)
    assert resumed.losses == straight.losses
    for a, b in zip(straight.ema_model.state_dict().values(), resumed.ema_model.state_dict().values()):
        assert torch.equal(a, b)


@needs_official
@pytest.mark.parametrize("kind", ["cdp3", "dp3"])
def test_official_actor_acts_in_a_collector_over_two_envs(bench, kind):
    from torchrl.collectors import Collector
    from torchrl.envs import SerialEnv

    from cdp.data import collect_demos
    from cdp.envs import make_env

    off = bench.load_official(OFFICIAL)
    ds = collect_demos("metaworld/reach", "point_cloud", episodes=1, seed=0, max_steps=60, progress=False, num_points=32)
    st = bench.official_settings(kind, n_obs_steps=2, n_action_steps=2, width=32, layers=1, down_dims=(16, 32, 64))
    if kind == "cdp3":
        st["scheduler"]["num_train_timesteps"] = st["policy"]["num_inference_steps"] = 4
    trainer = bench.OfficialTrainer(off, st, ds, steps=2, batch_size=4, seed=0).fit(2)
    actor = bench.OfficialActor(trainer.ema_model)
    # Episodes of 5 and 7 steps: the two envs fall out of phase, so rows need chunks at different times.
    env = SerialEnv(2, [lambda: make_env("metaworld/reach", obs="point_cloud", num_points=32, max_steps=5, obs_frames=2),
                        lambda: make_env("metaworld/reach", obs="point_cloud", num_points=32, max_steps=7, obs_frames=2,
                                         seed=1)])
    collector = Collector(env, actor, frames_per_batch=2 * 12, total_frames=2 * 12)
    data = next(iter(collector))
    collector.shutdown()
    action = data.get("action")
    assert action.shape == (2, 12, 4) and torch.isfinite(action).all()
    # the actions are the official policy's clipped samples unnormalised: inside the demonstrations' range,
    # padded by its width (a constant dimension, as reach's gripper, keeps the sample's own [-1, 1] scale)
    lo, hi = ds.frames.get("action").min(0).values, ds.frames.get("action").max(0).values
    span = (hi - lo).clamp(min=1.0)
    assert ((action >= lo - span) & (action <= hi + span)).all()
    # each env row started a fresh official episode at each reset: 12 steps of episodes of 5 (row 0) and 7
    # (row 1), two actions a chunk: row 0 is one step into its third episode (a chunk called), row 1 five in.
    assert actor.rows[0]["calls"] == 1 and actor.rows[1]["calls"] == 3
    if kind == "cdp3":
        assert actor.rows[1]["state"]["cache_start_idx"] == 2 * 2  # its cache moved two chunks on


@needs_official
def test_official_train_quick_mode_runs_resumes_and_reports(tmp_path):
    results = BENCH / "results"
    for f in results.glob("official_train_quick*"):
        shutil.rmtree(f) if f.is_dir() else f.unlink()  # the record's claims are a folder
    cmd = [sys.executable, "official_train.py", "--official", OFFICIAL, "--quick", "--work",
           str(tmp_path / "work")]
    proc = subprocess.run(cmd, cwd=BENCH, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    runs = json.loads((results / "official_train_quick_runs.json").read_text())
    assert sorted(runs) == sorted(f"reach/{k}/seed0" for k in ("official-cdp3", "official-dp3", "ours-cdp3", "ours-dp3"))
    assert all(len(r["evals"]) == 2 and r["final"] == r["evals"][-1] for r in runs.values())
    table = (results / "official_train_quick.md").read_text()
    assert "| reach | final | 1 / 1 / 1 / 1 |" in table and "| reach | top 1 | 1 / 1 / 1 / 1 |" in table and "39 / 24" in table
    assert (results / "official_train_quick.png").stat().st_size > 1000
    again = subprocess.run(cmd, cwd=BENCH, capture_output=True, text=True, timeout=300)  # all recorded: nothing reruns
    assert again.returncode == 0 and "seed0 evals" not in again.stdout
    # Runs cut off before they were recorded show in the report from their partial files, which resume them.
    for key in ("reach/official-dp3/seed0", "reach/ours-cdp3/seed0"):
        del runs[key]
    (results / "official_train_quick_runs.json").write_text(json.dumps(runs))
    partial = tmp_path / "official_train_quick" / "partial"
    partial.mkdir(parents=True, exist_ok=True)
    (partial / "reach-official-dp3-seed0.json").write_text(json.dumps({"evals": [0.3], "successes": [[True, False]]}))
    (partial / "reach-point_cloud-cdp.json").write_text(json.dumps({"evals": [0.25]}))
    shown = subprocess.run(cmd + ["--report-only"], cwd=BENCH, capture_output=True, text=True, timeout=300)
    assert shown.returncode == 0, shown.stderr[-3000:]
    table = (results / "official_train_quick.md").read_text()
    assert "in progress**, not in the tables (the same command continues it): reach official DP3 seed 0, 30 % at 2 " \
           "steps" in table and "reach our CDP3 seed 0, 25 % at 2 steps" in table
    assert "| reach | final | 1 / 0 / 0 / 1 |" in table
    # (0.3 and 0.25: no evaluation of 2 episodes gives them, so a redone one cannot pass as kept.)
    # Both were cut off in their last evaluation (their checkpoints are at the final step): the rerun resumes
    # there, keeps the evaluation made, makes the last, and ends the partial files, ours' (paper_table's name) too.
    rerun = subprocess.run(cmd, cwd=BENCH, capture_output=True, text=True, timeout=900)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    runs = json.loads((results / "official_train_quick_runs.json").read_text())
    assert sorted(runs) == sorted(f"reach/{k}/seed0" for k in ("official-cdp3", "official-dp3", "ours-cdp3", "ours-dp3"))
    assert runs["reach/official-dp3/seed0"]["evals"][0] == 0.3 and len(runs["reach/official-dp3/seed0"]["evals"]) == 2
    assert runs["reach/official-dp3/seed0"]["successes"][0] == [True, False]
    assert runs["reach/ours-cdp3/seed0"]["evals"][0] == 0.25 and len(runs["reach/ours-cdp3/seed0"]["evals"]) == 2
    assert not list(partial.glob("*.json"))


@needs_official
def test_official_train_quick_mode_pairs_lift_barrier_with_robofactory_runs(tmp_path):
    """A RoboFactory task takes robofactory.py's dataset, evaluation and budget (all checkpoints in its score),
    the official models its two-arm state and actions."""
    results = BENCH / "results"
    for f in results.glob("official_train_quick*"):
        shutil.rmtree(f) if f.is_dir() else f.unlink()  # the record's claims are a folder
    cmd = [sys.executable, "official_train.py", "--official", OFFICIAL, "--quick", "--tasks", "lift-barrier",
           "--work", str(tmp_path / "work")]
    proc = subprocess.run(cmd, cwd=BENCH, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    runs = json.loads((results / "official_train_quick_runs.json").read_text())
    assert sorted(runs) == sorted(f"lift-barrier/{k}/seed0" for k in
                                  ("official-cdp3", "official-dp3", "ours-cdp3", "ours-dp3"))
    assert all(len(r["evals"]) == 2 for r in runs.values())
    assert runs["lift-barrier/ours-dp3/seed0"]["from"] == "here"  # the quick record of ours is empty
    data = tmp_path / "official_train_quick" / "data"  # --quick's own work folder, beside the given one
    ds = DemoDataset.load(next(data.glob("lift-barrier-point_cloud-128-*-seed0")))
    assert ds.frames.get("point_cloud").shape[1:] == (128, 3) and ds.frames.get("action").shape[-1] == 16
    table = (results / "official_train_quick.md").read_text()
    assert "| lift-barrier | top 2 | 1 / 1 / 1 / 1 |" in table and "40 / 35" in table
    assert "RoboFactory budget" in table and "MetaWorld budget" not in table
