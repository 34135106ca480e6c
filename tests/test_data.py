"""Datasets on disk and CDP's training windows."""
import json

import pytest
import torch
from tensordict import TensorDict

from cdp import CDPConfig, CausalDiffusionPolicy
from cdp.data import DatasetError, DemoDataset, WindowSampler, collect_demos, fit_normalizer


def hand_built(lengths=(10, 7)):
    """Episodes whose values encode (episode, step): obs = 100 e + s, action = -(100 e + s)."""
    obs, act, ep, step = [], [], [], []
    for e, n in enumerate(lengths):
        s = torch.arange(n)
        code = (100 * e + s).float()
        obs.append(torch.stack([code, code + 0.5], -1))
        act.append(-code[:, None])
        ep.append(torch.full((n,), e))
        step.append(s)
    frames = TensorDict(observation=torch.cat(obs), action=torch.cat(act), episode=torch.cat(ep), step=torch.cat(step),
                        success=torch.ones(sum(lengths), 1, dtype=torch.bool), batch_size=[sum(lengths)])
    return DemoDataset(frames, {"obs_keys": ["observation"], "env": "hand-built"})


CFG = CDPConfig(history=4, n_valid=2, n_redundant=1, chunk=2, obs_frames=2, cyclic_period=8)


def code(x):
    return x[..., 0] if x.dim() > 1 else x


def test_window_in_the_middle_of_an_episode():
    w = WindowSampler(hand_built(), CFG, ["observation"]).window(torch.tensor([6]))
    assert w["observation"][0, :, 0].tolist() == [5, 6]
    assert (-w["action"][0, :, 0]).tolist() == [6, 7, 8]
    assert (-w["history", "action"][0, :, 0]).tolist() == [2, 3, 4, 5]
    assert w["history", "mask"][0].tolist() == [True] * 4
    # Chunk j's observation: the T_o frames ending at its first action (steps 2 and 4).
    assert w["history", "obs", "observation"][0, :, :, 0].tolist() == [[1, 2], [3, 4]]
    assert w["step"].tolist() == [6]


def test_window_at_episode_start_masks_history_and_pads_frames():
    w = WindowSampler(hand_built(), CFG, ["observation"]).window(torch.tensor([11]))  # episode 1, step 1
    assert w["observation"][0, :, 0].tolist() == [100, 101]
    assert w["history", "mask"][0].tolist() == [False, False, False, True]
    assert w["history", "action"][0, :3].abs().sum() == 0, "empty slots hold no invented action"
    assert (-w["history", "action"][0, 3, 0]).item() == 100
    assert w["history", "obs", "observation"][0, :, :, 0].tolist() == [[100, 100], [100, 100]]
    assert w["step"].tolist() == [1]
    w0 = WindowSampler(hand_built(), CFG, ["observation"]).window(torch.tensor([10]))
    assert not w0["history", "mask"].any()
    assert w0["observation"][0, :, 0].tolist() == [100, 100]


def test_window_at_episode_end_repeats_last_action():
    w = WindowSampler(hand_built(), CFG, ["observation"]).window(torch.tensor([9, 16]))
    assert (-w["action"][0, :, 0]).tolist() == [9, 9, 9]
    assert (-w["action"][1, :, 0]).tolist() == [106, 106, 106]
    # Never a frame of another episode.
    assert (w["history", "obs", "observation"][1] >= 100).all()


def test_sampled_windows_have_policy_shapes():
    ds = hand_built()
    cfg = CDPConfig(history=4, n_valid=2, n_redundant=1, chunk=2, d_model=32, n_layers=1, cyclic_period=8)
    batch = WindowSampler(ds, cfg, ["observation"]).sample(16, torch.Generator().manual_seed(0))
    assert batch["observation"].shape == (16, 2, 2)
    assert batch["action"].shape == (16, 3, 1)
    assert batch["history", "obs", "observation"].shape == (16, 2, 2, 2)
    from torchrl.data import Composite, Unbounded
    policy = CausalDiffusionPolicy.from_specs(Composite(observation=Unbounded(shape=(2, 2))), Unbounded(shape=(1,)), cfg)
    fit_normalizer(policy, ds)
    assert torch.isfinite(policy.loss(batch)["loss"])
    n = policy.normalizer.normalize("action", ds.frames["action"])
    assert n.min() == -1 and n.max() == 1


def test_round_trip_is_identical(tmp_path):
    ds = hand_built()
    ds.save(tmp_path / "d")
    back = DemoDataset.load(tmp_path / "d")
    assert set(back.frames.keys(True, True)) == set(ds.frames.keys(True, True))
    for key in ds.frames.keys(True, True):
        assert torch.equal(back.frames[key], ds.frames[key]), key
    assert back.meta["env"] == "hand-built" and back.meta["frames"] == 17 and back.meta["episodes"] == 2


def test_interrupted_write_does_not_load(tmp_path, monkeypatch):
    ds = hand_built()
    target = tmp_path / "d"

    def crash(self, path):
        path.mkdir(parents=True)
        (path / "partial").write_text("half")
        raise KeyboardInterrupt

    from torchrl.data import TensorDictReplayBuffer
    monkeypatch.setattr(TensorDictReplayBuffer, "dumps", crash)
    with pytest.raises(KeyboardInterrupt):
        ds.save(target)
    assert not target.exists()
    assert list(tmp_path.iterdir()) == [], "the temporary folder is removed"
    with pytest.raises(DatasetError, match="no such dataset folder"):
        DemoDataset.load(target)
    target.mkdir()
    (target / "buffer").mkdir()
    with pytest.raises(DatasetError, match="not a complete dataset"):
        DemoDataset.load(target)


def test_overwrite_keeps_old_until_new_is_complete(tmp_path):
    a, b = hand_built((5,)), hand_built((3, 3))
    a.save(tmp_path / "d")
    b.save(tmp_path / "d")
    assert len(DemoDataset.load(tmp_path / "d")) == 6
    assert [p.name for p in tmp_path.iterdir()] == ["d"]


def test_collect_records_how_it_was_made(tmp_path):
    ds = collect_demos("metaworld/reach", "state", episodes=2, seed=3, max_steps=60, out=tmp_path / "reach",
                       progress=False)
    meta = json.loads((tmp_path / "reach" / "meta.json").read_text())
    for field in ("env", "obs", "expert", "episodes", "seed", "versions", "expert_success_rate"):
        assert field in meta
    assert meta["seed"] == 3 and meta["episodes"] == 2 and meta["versions"]["metaworld"] == "3.1.1"
    assert ds.frames["observation"].shape == (len(ds), 39), "frames are stored unstacked"
    assert ds.frames["success"].any()
    ep0 = ds.frames[ds.frames["episode"] == 0]
    assert ep0["step"].tolist() == list(range(len(ep0)))
