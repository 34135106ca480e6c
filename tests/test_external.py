"""External datasets: a Minari dataset built here with Minari's own package, read through TorchRL's
MinariExperienceReplay into a cdp dataset, trains through the CLI."""
import json
import warnings

import numpy as np
import pytest
import torch

from helpers import TINY

from cdp.cli import main as cli
from cdp.data import DemoDataset


def _build_minari(dataset_id, episodes=2, steps=60):
    """MetaWorld reach expert episodes written as a Minari dataset (HDF5) by minari itself."""
    import gymnasium as gym
    import metaworld  # noqa: F401
    import minari
    from metaworld.policies import ENV_POLICY_MAP
    from minari.data_collector.episode_buffer import EpisodeBuffer

    env = gym.make("Meta-World/MT1", env_name="reach-v3", seed=0, max_episode_steps=steps, disable_env_checker=True)
    expert = ENV_POLICY_MAP["reach-v3"]()
    buffers = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=ep)
        O, A, R, TE, TR, S = [obs], [], [], [], [], []
        for t in range(steps):
            a = np.clip(expert.get_action(obs), -1, 1).astype(np.float32)
            obs, r, term, trunc, info = env.step(a)
            O.append(obs), A.append(a), R.append(r), TE.append(term), TR.append(trunc or t == steps - 1)
            S.append(bool(info["success"]))
            if term or trunc:
                break
        buffers.append(EpisodeBuffer(id=ep, seed=ep, observations=np.array(O), actions=np.array(A), rewards=R,
                                     terminations=TE, truncations=TR, infos={"success": np.array(S)}))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minari.create_dataset_from_buffers(dataset_id, buffers, observation_space=env.observation_space,
                                           action_space=env.action_space, algorithm_name="scripted",
                                           data_format="hdf5")
    return sum(len(b.actions) for b in buffers)


def test_a_local_minari_dataset_imports_and_trains(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    n = _build_minari("cdp-test/reach/expert-v0")
    out = tmp_path / "reach"
    assert cli(["import", "--minari", "cdp-test/reach/expert-v0", "--local", "--env", "metaworld/reach",
                "--out", str(out)]) == 0
    assert "imported 2 episodes" in capsys.readouterr().out
    ds = DemoDataset.load(out)
    # The values are the expert's, not zeros (what torchrl 0.14.1's MinariExperienceReplay returns).
    import minari

    first = next(minari.load_dataset("cdp-test/reach/expert-v0").iterate_episodes())
    assert torch.equal(ds.frames["observation"][:len(first.actions)], torch.as_tensor(first.observations[:-1]).float())
    assert torch.equal(ds.frames["action"][:len(first.actions)], torch.as_tensor(first.actions))
    assert len(ds) == n and ds.frames["observation"].shape == (n, 39) and ds.frames["action"].shape == (n, 4)
    assert ds.frames["episode"].unique().tolist() == [0, 1]
    assert ds.frames["step"][ds.frames["episode"] == 1].tolist() == list(range(int((ds.frames["episode"] == 1).sum())))
    assert ds.frames["success"].any(), "the expert's success flags came through Minari's infos"
    meta = json.loads((out / "meta.json").read_text())
    assert meta["source"] == {"minari": "cdp-test/reach/expert-v0"} and meta["env"] == "metaworld/reach"
    assert cli(["train", "--data", str(out), "--out", str(tmp_path / "run"), "--steps", "3", "--eval-episodes", "0",
                "--quiet", "--set", *TINY]) == 0
    assert torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)["step"] == 3
    # Offline, a dataset that is not in the local cache is one clear line.
    assert cli(["import", "--minari", "cdp-test/none/expert-v0", "--local", "--out", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cdp-test/none/expert-v0" in err[0]
    assert not (tmp_path / "none").exists() or not any((tmp_path / "none").iterdir())


def test_torchrl_minari_reader_still_returns_zeros(tmp_path, monkeypatch):
    """Why cdp reads Minari itself: torchrl 0.14.1's MinariExperienceReplay fills its data, then keeps an
    empty ``memmap_like`` copy. When this fails, TorchRL is fixed and ``from_minari`` can use it again."""
    from torchrl.data.datasets.minari_data import MinariExperienceReplay

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    _build_minari("cdp-test/zeros/expert-v0", episodes=2, steps=10)
    rb = MinariExperienceReplay("cdp-test/zeros/expert-v0", batch_size=2, root=str(tmp_path / "torchrl"),
                                load_from_local_minari=True)
    data = rb.storage[:len(rb)]
    assert len(rb) == 20 and data["observation"].abs().sum() == 0 and data["action"].abs().sum() == 0
