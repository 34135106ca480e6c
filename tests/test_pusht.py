"""Push-T: every observation type, seeding, the package's success rule, the scripted expert, and the
whole CLI at a tiny size."""
import numpy as np
import pytest
import torch

from helpers import TINY

from cdp.cli import main as cli
from cdp.envs import default_max_steps, make_env, make_expert


@pytest.mark.parametrize("obs, key, shape", [("state", "observation", (5,)), ("keypoints", "keypoints", (16,)),
                                             ("pixels", "pixels", (3, 96, 96))])
def test_pusht_env_gives_the_policy_keys(obs, key, shape):
    env = make_env("pusht/push-t", obs=obs, max_steps=3, seed=4)
    td = env.rollout(3)
    assert td[key].shape == (3, 2, *shape) and td["action"].shape == (3, 2)
    assert td["next", "success"].shape == (3, 1) and not td["next", "success"].any()
    if obs != "state":
        assert td["agent_pos"].shape == (3, 2, 2)
    if obs == "pixels":
        assert td["pixels"].dtype == torch.uint8 and td["pixels"].float().std() > 5
    env.set_seed(4)
    first = env.reset()["expert_state"]
    env.set_seed(4)
    assert torch.equal(env.reset()["expert_state"], first)
    env.set_seed(5)
    assert not torch.equal(env.reset()["expert_state"], first)


def test_success_is_the_packages_coverage_rule():
    from cdp.envs.pusht import make_pusht_gym

    env = make_pusht_gym("push-t", obs="state", terminate_on_success=True)
    # The package sets the angle after the position, turning about the centre of gravity (0, 45):
    # this start puts the block's origin on the goal (256, 256) at pi / 4.
    c = 45 * np.sin(np.pi / 4)
    goal_start = [256 - c, 256 - 45 + c]
    env.reset(seed=0, options={"reset_to_state": [100, 100, *goal_start, np.pi / 4]})
    obs, _, terminated, _, info = env.step(np.array([100.0, 100.0]))
    assert obs["success"][0] and info["coverage"] > 0.95 and terminated
    env.reset(seed=0, options={"reset_to_state": [100, 100, *goal_start, np.pi / 4 + 0.1]})
    obs, _, terminated, _, info = env.step(np.array([100.0, 100.0]))
    assert not obs["success"][0] and info["coverage"] < 0.95 and not terminated


def test_the_expert_pushes_the_t_home_on_fixed_seeds():
    env = make_env("pusht/push-t", obs="state", max_steps=default_max_steps("pusht/push-t"), terminate_on_success=True)
    expert = make_expert("pusht/push-t")
    for seed in (0, 1, 2):
        env.set_seed(seed)
        td = env.rollout(300, expert, break_when_any_done=True)
        assert bool(td["next", "success"].any()), f"seed {seed}"
        assert ((td["action"] >= 0) & (td["action"] <= 512)).all()


def test_collect_train_eval_on_pusht_through_the_cli(tmp_path, capsys):
    data, run = tmp_path / "data", tmp_path / "run"
    assert cli(["collect", "--env", "pusht/push-t", "--obs", "keypoints", "--episodes", "2", "--out", str(data),
                "--quiet"]) == 0
    assert "expert success 100%" in capsys.readouterr().out
    assert cli(["train", "--data", str(data), "--out", str(run), "--steps", "2", "--eval-episodes", "0", "--quiet",
                "--set", *TINY]) == 0
    assert cli(["eval", "--checkpoint", str(run / "checkpoint.pt"), "--episodes", "1", "--max-steps", "5", "--quiet",
                "--json", str(tmp_path / "e.json")]) == 0
    assert "| pusht/push-t | keypoints | 0.0 | none | 1 |" in capsys.readouterr().out
    import json

    result = json.loads((tmp_path / "e.json").read_text())["results"][0]
    assert 0.0 <= result["mean_max_reward"] <= 1.0  # Push-T's reward: coverage / 0.95, capped at 1
