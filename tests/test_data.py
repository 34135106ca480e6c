"""Datasets on disk (atomic, verified, never unpickled, lazily mapped) and the training windows
as a TorchRL sampler over any storage of episodes."""
import hashlib
import json
import os
import subprocess
import sys
import textwrap

import pytest
import torch
from helpers import reference_windows
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer

from cdp import CDPConfig, CausalDiffusionPolicy
from cdp.data import (DatasetError, DemoDataset, WindowSampler, assemble_windows, collect_demos, fit_normalizer,
                      state_free_replay_buffer)


def hand_built(lengths=(10, 7), width=2):
    """Episodes whose values encode (episode, step): obs = 100 e + s, action = -(100 e + s)."""
    obs, act, ep, step = [], [], [], []
    for e, n in enumerate(lengths):
        s = torch.arange(n)
        code = (100 * e + s).float()
        obs.append(torch.stack([code + 0.5 * i for i in range(width)], -1))
        act.append(-code[:, None])
        ep.append(torch.full((n,), e))
        step.append(s)
    frames = TensorDict(observation=torch.cat(obs), action=torch.cat(act), episode=torch.cat(ep), step=torch.cat(step),
                        success=torch.ones(sum(lengths), 1, dtype=torch.bool), batch_size=[sum(lengths)])
    meta = {"obs_keys": ["observation"], "env": "hand-built", "obs_shapes": {"observation": [width]}, "action_dim": 1}
    return DemoDataset(frames, meta)


CFG = CDPConfig(history=4, n_valid=2, n_redundant=1, chunk=2, obs_frames=2, cyclic_period=8)


def windows_at(ds, t, cfg=CFG):
    return assemble_windows(WindowSampler(cfg).sample_at(ds.storage(), t), cfg, ["observation"])


def test_window_in_the_middle_of_an_episode():
    w = windows_at(hand_built(), torch.tensor([6]))
    assert w["observation"][0, :, 0].tolist() == [5, 6]
    assert (-w["action"][0, :, 0]).tolist() == [6, 7, 8]
    assert (-w["history", "action"][0, :, 0]).tolist() == [2, 3, 4, 5]
    assert w["history", "mask"][0].tolist() == [True] * 4
    # Chunk j's observation: the T_o frames ending at its first action (steps 2 and 4).
    assert w["history", "obs", "observation"][0, :, :, 0].tolist() == [[1, 2], [3, 4]]
    assert w["step"].tolist() == [6]


def test_window_at_episode_start_masks_history_and_pads_frames():
    w = windows_at(hand_built(), torch.tensor([11]))  # episode 1, step 1
    assert w["observation"][0, :, 0].tolist() == [100, 101]
    assert w["history", "mask"][0].tolist() == [False, False, False, True]
    assert w["history", "action"][0, :3].abs().sum() == 0, "empty slots hold no invented action"
    assert (-w["history", "action"][0, 3, 0]).item() == 100
    assert w["history", "obs", "observation"][0, :, :, 0].tolist() == [[100, 100], [100, 100]]
    assert w["step"].tolist() == [1]
    w0 = windows_at(hand_built(), torch.tensor([10]))
    assert not w0["history", "mask"].any()
    assert w0["observation"][0, :, 0].tolist() == [100, 100]


def test_window_at_episode_end_repeats_last_action():
    w = windows_at(hand_built(), torch.tensor([9, 16]))
    assert (-w["action"][0, :, 0]).tolist() == [9, 9, 9]
    assert (-w["action"][1, :, 0]).tolist() == [106, 106, 106]
    assert (w["history", "obs", "observation"][1] >= 100).all(), "never a frame of another episode"


@pytest.mark.parametrize("cfg", [CFG, CFG.replace(obs_frames=1), CFG.replace(obs_frames=3, history=6, cyclic_period=12),
                                 CFG.replace(history=0)])
def test_windows_equal_the_reference_index_arithmetic_everywhere(cfg):
    ds = hand_built((10, 3, 7))
    t = torch.arange(len(ds))
    w = windows_at(ds, t, cfg)
    ref = reference_windows(ds.frames, cfg, ["observation"], t)
    assert set(map(str, w.keys(True, True))) == set(map(str, ref.keys(True, True)))
    for key in ref.keys(True, True):
        assert torch.equal(w[key], ref[key]), key


def test_a_replay_buffer_with_the_window_sampler_trains_the_policy():
    ds = hand_built()
    cfg = CFG.replace(d_model=32, n_layers=1)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), sampler=WindowSampler(cfg), batch_size=16)
    rb.extend(ds.frames)
    from torchrl.data import Composite, Unbounded

    policy = CausalDiffusionPolicy.from_specs(Composite(observation=Unbounded(shape=(2, 2))), Unbounded(shape=(1,)), cfg)
    fit_normalizer(policy, rb)
    sample = rb.sample()
    assert sample.batch_size == (16, WindowSampler(cfg).window_length())
    loss = policy.loss(sample)["loss"]
    assert torch.isfinite(loss)
    loss.backward()
    n = policy.normalizer.normalize("action", ds.frames["action"])
    assert n.min() == -1 and n.max() == 1


@pytest.fixture(scope="module")
def collected():
    """Two expert episodes of MetaWorld reach gathered by a Collector into a memmap buffer."""
    from torchrl.collectors import Collector

    from cdp.envs import make_env, make_expert

    env = make_env("metaworld/reach", obs="state", max_steps=30, seed=0)
    collector = Collector(env, make_expert("metaworld/reach"), frames_per_batch=30, total_frames=60)
    rb = state_free_replay_buffer(LazyMemmapStorage(100), sampler=WindowSampler(CFG, frames_stacked=True), batch_size=8)
    for batch in collector:
        rb.extend(batch)
    collector.shutdown()
    return rb


def test_a_collector_filled_buffer_gives_the_reference_windows_and_trains(collected, tmp_path):
    from cdp.train import Trainer, TrainConfig

    rb = collected
    stored = rb.storage[:len(rb)]
    # The same episodes as a dataset would hold them: one frame each, episode ids from the collector.
    frames = TensorDict(observation=stored["observation"][:, -1], action=stored["action"],
                        episode=stored["collector", "traj_ids"], batch_size=[len(rb)])
    assert frames["episode"].unique().numel() == 2
    t = torch.arange(len(rb))
    w = assemble_windows(rb.sampler.sample_at(rb.storage, t), CFG, ["observation"])
    ref = reference_windows(frames, CFG, ["observation"], t)
    for key in ref.keys(True, True):
        assert torch.equal(w[key], ref[key]), key
    cfg = CFG.replace(d_model=32, n_layers=1)
    rb.sampler.config = cfg
    from torchrl.data import Composite, Unbounded

    policy = CausalDiffusionPolicy.from_specs(Composite(observation=Unbounded(shape=(2, 39))), Unbounded(shape=(4,)), cfg)
    trainer = Trainer(policy, rb, TrainConfig(steps=3, batch_size=8, warmup_steps=1, log_every=1), tmp_path, progress=False)
    trainer.fit()
    assert trainer.step == 3 and all(torch.isfinite(torch.tensor(trainer.history)))


def test_round_trip_is_identical_and_mapped_read_only(tmp_path):
    ds = hand_built()
    ds.save(tmp_path / "d")
    back = DemoDataset.load(tmp_path / "d")
    assert set(back.frames.keys(True, True)) == set(ds.frames.keys(True, True))
    for key in ds.frames.keys(True, True):
        assert torch.equal(back.frames[key], ds.frames[key]), key
    assert back.meta["env"] == "hand-built" and back.meta["frames"] == 17 and back.meta["episodes"] == 2
    before = _digests(tmp_path / "d")
    back.frames["observation"][:] = -1  # changes the mapped tensor in memory only
    assert _digests(tmp_path / "d") == before
    assert torch.equal(DemoDataset.load(tmp_path / "d").frames["observation"], ds.frames["observation"])
    assert not [p for p in (tmp_path / "d").iterdir() if p.suffix == ".pkl"], "no pickle is ever written"


def _digests(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir()) if p.is_file()}


class _Boom:
    def __init__(self, flag):
        self.flag = flag

    def __reduce__(self):
        return (os.system, (f"touch {self.flag}",))


def test_a_planted_pickle_is_never_executed(tmp_path):
    import pickle

    ds = hand_built()
    ds.save(tmp_path / "d")
    flag = tmp_path / "pwned"
    for name in ("prefetch.pkl", "meta.pkl", "observation.bin.pkl"):
        (tmp_path / "d" / name).write_bytes(pickle.dumps(_Boom(flag)))
    DemoDataset.load(tmp_path / "d")
    assert not flag.exists()
    # A folder in the old format (TorchRL's dumps, which loads by unpickling) is refused unread.
    old = tmp_path / "old"
    (old / "buffer").mkdir(parents=True)
    (old / "buffer" / "prefetch.pkl").write_bytes(pickle.dumps(_Boom(flag)))
    (old / "meta.json").write_text(json.dumps({"format": "cdp.DemoDataset/1", "frames": 1}))
    with pytest.raises(DatasetError, match="older cdp"):
        DemoDataset.load(old)
    assert not flag.exists()


@pytest.mark.parametrize("fault", ["truncated", "altered", "missing", "bad meta"])
def test_a_damaged_dataset_is_refused_by_name_and_left_as_it_was(tmp_path, fault):
    ds = hand_built()
    ds.save(tmp_path / "d")
    target = tmp_path / "d" / "observation.bin"
    if fault == "truncated":
        target.write_bytes(target.read_bytes()[:-8])
        needle = "observation.bin: truncated"
    elif fault == "altered":
        data = bytearray(target.read_bytes())
        data[5] ^= 0xFF
        target.write_bytes(bytes(data))
        needle = "observation.bin: altered"
    elif fault == "missing":
        target.unlink()
        needle = "observation.bin: missing"
    else:
        meta = json.loads((tmp_path / "d" / "meta.json").read_text())
        meta["files"][0]["file"] = "../../etc/passwd"
        (tmp_path / "d" / "meta.json").write_text(json.dumps(meta))
        needle = "points outside the dataset"
    before = _digests(tmp_path / "d")
    with pytest.raises(DatasetError, match=needle.replace("(", r"\(")):
        DemoDataset.load(tmp_path / "d")
    assert _digests(tmp_path / "d") == before, "a failed load writes nothing"


def test_interrupted_write_does_not_load(tmp_path, monkeypatch):
    ds = hand_built()
    target = tmp_path / "d"
    import cdp.data.storage as storage

    def crash(f, tensor):
        f.write(b"half")
        raise KeyboardInterrupt

    monkeypatch.setattr(storage, "_write_bytes", crash)
    with pytest.raises(KeyboardInterrupt):
        ds.save(target)
    assert not target.exists()
    assert list(tmp_path.iterdir()) == [], "the temporary folder is removed"
    with pytest.raises(DatasetError, match="no such dataset folder"):
        DemoDataset.load(target)
    target.mkdir()
    (target / "observation.bin").write_text("x")
    with pytest.raises(DatasetError, match="not a complete dataset"):
        DemoDataset.load(target)


def test_overwrite_keeps_old_until_new_is_complete_and_never_a_users_folder(tmp_path):
    a, b = hand_built((5,)), hand_built((3, 3))
    a.save(tmp_path / "d")
    b.save(tmp_path / "d")
    assert len(DemoDataset.load(tmp_path / "d")) == 6
    assert [p.name for p in tmp_path.iterdir()] == ["d"]
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "thesis.tex").write_text("years of work")
    with pytest.raises(DatasetError, match="thesis.tex"):
        a.save(tmp_path / "mine")
    assert (tmp_path / "mine" / "thesis.tex").read_text() == "years of work"


def test_append_is_committed_by_its_manifest_and_a_killed_one_leaves_the_dataset_as_it_was(tmp_path, monkeypatch):
    hand_built((5,)).save(tmp_path / "d")
    before = DemoDataset.load(tmp_path / "d")
    import cdp.data.storage as storage

    real = storage._write_meta

    def killed(folder, meta):
        raise KeyboardInterrupt  # after the bytes, before the manifest

    monkeypatch.setattr(storage, "_write_meta", killed)
    with pytest.raises(KeyboardInterrupt):
        DemoDataset.append(tmp_path / "d", hand_built((4,)))
    monkeypatch.setattr(storage, "_write_meta", real)
    after_kill = DemoDataset.load(tmp_path / "d")  # the tail bytes past the manifest are not part of it
    assert len(after_kill) == 5 and torch.equal(after_kill.frames["observation"], before.frames["observation"])
    DemoDataset.append(tmp_path / "d", hand_built((4, 2)))
    grown = DemoDataset.load(tmp_path / "d")
    assert len(grown) == 11 and grown.frames["episode"].unique().tolist() == [0, 1, 2]
    assert (tmp_path / "d" / "observation.bin").stat().st_size == 11 * 2 * 4, "the killed tail was cut"
    with pytest.raises(DatasetError, match="'observation' is torch.float32 \\[3\\]"):
        DemoDataset.append(tmp_path / "d", hand_built((2,), width=3))


def test_collection_resumes_and_never_writes_over_a_users_folder(tmp_path, capsys):
    from cdp.cli import main as cli

    out = tmp_path / "reach"
    first = collect_demos("metaworld/reach", "state", episodes=1, seed=3, max_steps=60, out=out, progress=False)
    ep0 = first.frames["observation"].clone()
    ds = collect_demos("metaworld/reach", "state", episodes=3, seed=3, max_steps=60, out=out, progress=False)
    assert ds.n_episodes == 3 and ds.frames["episode"].unique().tolist() == [0, 1, 2]
    assert torch.equal(ds.frames["observation"][:len(ep0)], ep0), "the first episode is kept as it was"
    starts = ds.frames["observation"][ds.frames["step"] == 0]
    assert (starts[1:] - starts[0]).abs().max() > 1e-3, "the continued collection does not repeat layouts"
    meta = json.loads((out / "meta.json").read_text())
    assert meta["episodes"] == 3 and meta["attempts"] >= 3 and meta["seed"] == 3
    with pytest.raises(DatasetError, match="obs='state'"):
        collect_demos("metaworld/reach", "pixels", episodes=4, seed=3, max_steps=60, out=out, progress=False)
    # A user's folder is refused by the CLI with one line and left untouched.
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    assert cli(["collect", "--env", "metaworld/reach", "--episodes", "1", "--out", str(mine), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "notes.txt" in err[0]
    assert [p.name for p in mine.iterdir()] == ["notes.txt"] and (mine / "notes.txt").read_text() == "keep"
    # The CLI continues a dataset of the same env and observation type.
    assert cli(["collect", "--env", "metaworld/reach", "--episodes", "4", "--max-steps", "60", "--seed", "3",
                "--out", str(out), "--quiet"]) == 0
    assert DemoDataset.load(out).n_episodes == 4


def test_a_dataset_larger_than_the_memory_budget_trains_without_being_loaded(tmp_path):
    """640 MB of 64 x 64 images on disk; training may grow the process's own memory by at most 100 MB.

    Measured as anonymous memory (``RssAnon``): a loaded dataset lives there, while the pages of a
    memory-mapped file that windows touch are page cache (``RssFile``) the kernel can drop.
    """
    n = 52_000
    frames = TensorDict(pixels=torch.zeros(n, 3, 64, 64, dtype=torch.uint8), agent_pos=torch.zeros(n, 4),
                        action=torch.zeros(n, 4), episode=torch.arange(n) // 100, step=torch.arange(n) % 100,
                        batch_size=[n])
    frames["pixels"][::7] = 255
    meta = {"obs_keys": ["pixels", "agent_pos"], "obs_shapes": {}, "action_dim": 4, "env": "big"}
    DemoDataset(frames, meta).save(tmp_path / "big")
    del frames
    size = sum(p.stat().st_size for p in (tmp_path / "big").iterdir())
    assert size > 600e6
    script = textwrap.dedent(f"""
        import resource, torch
        from torchrl.data import Composite, Unbounded
        from cdp import CDPConfig, CausalDiffusionPolicy
        from cdp.data import DemoDataset
        from cdp.train import Trainer, TrainConfig
        def rss_mb():
            for line in open("/proc/self/status"):
                if line.startswith("RssAnon"):
                    return int(line.split()[1]) / 1024
        cfg = CDPConfig(history=8, n_valid=4, n_redundant=0, chunk=4, d_model=32, n_layers=1, cyclic_period=16)
        spec = Composite(pixels=Unbounded(shape=(2, 3, 64, 64), dtype=torch.uint8), agent_pos=Unbounded(shape=(2, 4)))
        policy = CausalDiffusionPolicy.from_specs(spec, Unbounded(shape=(4,)), cfg, seed=0)
        Trainer(policy, DemoDataset.load({str(tmp_path / 'big')!r}), TrainConfig(steps=2, batch_size=16, warmup_steps=1),
                {str(tmp_path / 'warm')!r}, progress=False).fit()
        base = rss_mb()
        ds = DemoDataset.load({str(tmp_path / 'big')!r})
        trainer = Trainer(policy, ds, TrainConfig(steps=5, batch_size=16, warmup_steps=1), {str(tmp_path / 'run')!r},
                          progress=False)
        trainer.fit()
        print("GROWTH", rss_mb() - base, trainer.step)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    growth, steps = proc.stdout.split("GROWTH")[1].split()
    assert int(steps) == 5
    print(f"anonymous memory growth {float(growth):.1f} MB")
    assert float(growth) < 100, f"training grew the process by {growth} MB over a {size / 1e6:.0f} MB dataset"
