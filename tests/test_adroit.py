"""Adroit hammer and pen: every observation type, seeding, the success flag, and training from a
small Minari dataset built here (the real source, D4RL's expert data, needs a network)."""
import warnings

import numpy as np
import pytest
import torch

from helpers import TINY

from cdp.cli import main as cli
from cdp.envs import make_env, make_expert

warnings.filterwarnings("ignore", message=".*reward functions were updated.*")


@pytest.mark.parametrize("obs", ["state", "pixels", "point_cloud"])
@pytest.mark.parametrize("task, state_dim, hand", [("hammer", 46, 26), ("pen", 45, 24)])
def test_adroit_env_gives_the_policy_keys(task, state_dim, hand, obs):
    env = make_env(f"adroit/{task}", obs=obs, max_steps=3, seed=5)
    try:
        td = env.rollout(3)
        assert td["action"].shape == (3, hand)
        assert td["next", "success"].shape == (3, 1) and td["next", "success"].dtype == torch.bool
        assert bool(td["next", "truncated"][-1])
        if obs == "state":
            assert td["observation"].shape == (3, 2, state_dim)
        else:
            assert td["agent_pos"].shape == (3, 2, hand)
        if obs == "pixels":
            assert td["pixels"].shape == (3, 2, 3, 84, 84) and td["pixels"].float().std() > 5
        if obs == "point_cloud":
            pc = td["point_cloud"]
            assert pc.shape == (3, 2, 512, 3) and torch.unique(pc[0, -1], dim=0).shape[0] > 400
            low, high = torch.tensor([-0.4, -0.55, 0.01]), torch.tensor([0.4, 0.3, 0.6])
            assert bool(((pc >= low - 1e-4) & (pc <= high + 1e-4)).all())
        key = {"state": "observation", "pixels": "agent_pos", "point_cloud": "point_cloud"}[obs]
        env.set_seed(5)
        a = env.reset()[key]
        env.set_seed(5)
        torch.testing.assert_close(env.reset()[key], a)
    finally:
        env.close()


def test_adroit_success_flag_follows_the_suite():
    from cdp.envs.adroit import make_adroit_gym

    env = make_adroit_gym("pen", obs="state", terminate_on_success=True)
    base = env.unwrapped
    env.reset(seed=0)
    zero = np.zeros(env.action_space.shape, dtype=np.float32)
    obs, _, terminated, _, info = env.step(zero)
    assert not obs["success"][0] and not info["success"] and not terminated
    # Turn the target to the pen's own orientation: the suite's rule (orientation and place) now holds.
    state = base.get_env_state()
    state["desired_orien"] = base.data.xquat[base.model.body("Object").id].copy()
    base.set_env_state(state)
    obs, _, terminated, _, info = env.step(zero)
    assert obs["success"].shape == (1,) and obs["success"][0] and info["success"] and terminated
    with pytest.raises(ValueError, match="no scripted expert"):
        make_expert("adroit/hammer")


def test_training_from_a_small_local_adroit_dataset(tmp_path, monkeypatch, capsys):
    import gymnasium as gym
    import gymnasium_robotics
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    gym.register_envs(gymnasium_robotics)
    env = gym.make("AdroitHandHammer-v1", max_episode_steps=30)
    rng = np.random.default_rng(0)
    buffers = []
    for ep in range(2):
        obs, _ = env.reset(seed=ep)
        O, A, R, TE, TR, S = [obs], [], [], [], [], []
        for t in range(30):
            a = rng.uniform(-0.3, 0.3, env.action_space.shape).astype(np.float32)
            obs, r, term, trunc, info = env.step(a)
            O.append(obs), A.append(a), R.append(r), TE.append(False), TR.append(t == 29), S.append(bool(info["success"]))
        buffers.append(EpisodeBuffer(id=ep, seed=ep, observations=np.array(O), actions=np.array(A), rewards=R,
                                     terminations=TE, truncations=TR, infos={"success": np.array(S)}))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minari.create_dataset_from_buffers("cdp-test/hammer/random-v0", buffers, observation_space=env.observation_space,
                                           action_space=env.action_space, algorithm_name="random", data_format="hdf5")
    data = tmp_path / "hammer"
    assert cli(["import", "--minari", "cdp-test/hammer/random-v0", "--local", "--env", "adroit/hammer",
                "--out", str(data)]) == 0
    assert cli(["train", "--data", str(data), "--out", str(tmp_path / "run"), "--steps", "2", "--eval-episodes", "0",
                "--quiet", "--set", *TINY]) == 0
    capsys.readouterr()
    assert cli(["eval", "--checkpoint", str(tmp_path / "run" / "checkpoint.pt"), "--episodes", "1", "--max-steps", "5",
                "--quiet", "--json", str(tmp_path / "e.json")]) == 0
    assert "| adroit/hammer | state | 0.0 | none | 1 |" in capsys.readouterr().out
