"""MetaWorld envs: every task and observation type, point clouds, experts, degradations."""
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from cdp.envs import GaussianNoise, LowerResolution, SubsamplePoints, list_envs, make_env, make_expert
from cdp.envs.metaworld import METAWORLD_TASKS, PAPER_TASKS, WORKSPACE, farthest_point_sample

TASKS = [f"metaworld/{t}" for t in PAPER_TASKS]  # every observation type; the rest below, in state


def test_registry_lists_the_paper_tasks():
    assert set(TASKS) <= set(list_envs())
    with pytest.raises(ValueError, match="unknown env 'metaworld/fly'; metaworld tasks: assembly, basketball, bin-picking"):
        make_env("metaworld/fly")


@pytest.mark.parametrize("name", TASKS)
@pytest.mark.parametrize("obs", ["state", "pixels", "point_cloud"])
def test_task_builds_and_steps(name, obs):
    env = make_env(name, obs=obs, max_steps=4, image_size=32, num_points=64, depth_size=64)
    check_env_specs(env)
    td = env.rollout(4, make_expert(name))
    assert td["next", "truncated"][-1].item()
    keys = {"state": {"observation": (2, 39)}, "pixels": {"pixels": (2, 3, 32, 32), "agent_pos": (2, 4)},
            "point_cloud": {"point_cloud": (2, 64, 3), "agent_pos": (2, 4)}}[obs]
    for key, shape in keys.items():
        assert td[key].shape == (4, *shape)
    assert td["next", "success"].dtype == torch.bool
    if obs == "pixels":
        assert td["pixels"].dtype == torch.uint8 and td["pixels"].float().std() > 5
    env.close()


@pytest.mark.parametrize("name", TASKS)
def test_point_cloud_lies_in_crop_and_on_the_object(name):
    env = make_env(name, obs="point_cloud", max_steps=5)
    td = env.reset()
    cloud = td["point_cloud"][-1]
    low, high = (torch.tensor(b, dtype=cloud.dtype) for b in WORKSPACE["default"])
    assert ((cloud >= low) & (cloud <= high)).all()
    assert cloud.unique(dim=0).shape[0] >= 500, "the crop must keep enough distinct points"
    state = td["expert_state"].float()
    obj, hand = state[4:7], state[:3]
    # The object and the gripper are seen: some point lies within a few cm of each.
    assert (cloud - obj).norm(dim=-1).min() < 0.04
    assert (cloud - hand).norm(dim=-1).min() < 0.08
    env.close()


@pytest.mark.parametrize("camera", ["corner", "corner2", "corner4"])
def test_images_are_upright(camera):
    """Cameras pitched down at the table: rays at the top of an upright image travel further."""
    from cdp.envs.metaworld import make_metaworld_gym

    env = make_metaworld_gym("reach", obs="pixels", camera=camera)
    env.reset(seed=0)
    depth = env.upright(env._render(depth=True))
    env.close()
    assert np.median(depth[:20]) > np.median(depth[-20:])


@pytest.mark.parametrize("name", TASKS)
def test_expert_succeeds(name):
    env = make_env(name, obs="state", max_steps=200)
    expert = make_expert(name)
    for seed in (0, 1):
        env.set_seed(seed)
        td = env.rollout(200, expert)
        assert td["next", "success"].any(), f"{name} seed {seed}"
    env.close()


def test_farthest_point_sampling_spreads_points():
    g = torch.Generator().manual_seed(0)
    cluster = torch.randn(1000, 3, generator=g) * 0.01
    outlier = torch.tensor([[5.0, 5.0, 5.0]])
    picked = farthest_point_sample(torch.cat([cluster, outlier]), 8)
    assert (picked == outlier).all(-1).any(), "FPS must reach the far point"
    assert farthest_point_sample(cluster[:3], 8).shape == (8, 3)


def test_gaussian_noise_changes_only_its_key():
    t = GaussianNoise("point_cloud", std=0.05, seed=0)
    td = TensorDict(point_cloud=torch.zeros(128, 3), agent_pos=torch.ones(4), pixels=torch.zeros(3, 8, 8, dtype=torch.uint8))
    out = t(td.clone())
    assert torch.equal(out["agent_pos"], td["agent_pos"]) and torch.equal(out["pixels"], td["pixels"])
    assert abs(out["point_cloud"].std().item() - 0.05) < 0.01
    img = GaussianNoise("pixels", std=0.1, seed=0)(td.clone())["pixels"]
    assert img.dtype == torch.uint8 and img.float().mean() > 5


def test_subsample_and_lower_resolution():
    td = TensorDict(point_cloud=torch.randn(512, 3), pixels=torch.randint(0, 255, (3, 84, 84), dtype=torch.uint8),
                    agent_pos=torch.ones(4))
    sub = SubsamplePoints("point_cloud", 64, seed=0)(td.clone())
    assert sub["point_cloud"].shape == (64, 3)
    rows = (sub["point_cloud"][:, None] == td["point_cloud"][None]).all(-1).any(-1)
    assert rows.all(), "subsampled points are points of the cloud"
    low = LowerResolution("pixels", 21)(td.clone())
    assert low["pixels"].shape == (3, 84, 84) and low["pixels"].dtype == torch.uint8
    assert low["pixels"].unique().numel() < td["pixels"].unique().numel() or not torch.equal(low["pixels"], td["pixels"])
    blocks = low["pixels"].float().unfold(1, 4, 4).unfold(2, 4, 4)
    assert (blocks.amax((-1, -2)) == blocks.amin((-1, -2))).all(), "each 4x4 block is one coarse pixel"
    assert torch.equal(low["agent_pos"], td["agent_pos"]) and torch.equal(low["point_cloud"], td["point_cloud"])


def test_degradation_in_env_changes_only_that_key():
    env = make_env("metaworld/reach", obs="point_cloud", max_steps=3, num_points=128,
                   transforms=[GaussianNoise("point_cloud", std=0.1, seed=0)])
    clean = make_env("metaworld/reach", obs="point_cloud", max_steps=3, num_points=128)
    a, b = env.reset(), clean.reset()
    assert torch.equal(a["agent_pos"], b["agent_pos"])
    d = (a["point_cloud"] - b["point_cloud"]).std().item()
    assert 0.07 < d < 0.13
    env.close()
    clean.close()


def test_a_simulator_added_in_one_file_runs_collect_train_eval(tmp_path):
    """The DexArt adapter contract, with a fake DexArt: registered through $CDP_ENV_PLUGINS, it needs
    nothing else to go through the whole CLI."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from helpers import TINY

    env = {**os.environ, "CDP_ENV_PLUGINS": "fake_dexart",
           "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")])}

    def cdp(*args):
        proc = subprocess.run([sys.executable, "-m", "cdp.cli", *args], capture_output=True, text=True, env=env,
                              timeout=300)
        assert proc.returncode == 0, proc.stderr[-2000:]
        return proc.stdout

    out = cdp("collect", "--env", "dexart/laptop", "--obs", "point_cloud", "--episodes", "2", "--out",
              str(tmp_path / "d"), "--quiet")
    assert "expert success 100%" in out
    cdp("train", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "r"), "--steps", "2", "--eval-episodes", "0",
        "--quiet", "--set", *TINY)
    # Demonstrations stop at the 60-step cap; the policy is evaluated at the task's own 80 steps.
    from cdp.policy import read_checkpoint

    assert read_checkpoint(tmp_path / "r" / "checkpoint.pt")["run"]["eval_max_steps"] == 80
    shown = cdp("eval", "--checkpoint", str(tmp_path / "r" / "checkpoint.pt"), "--episodes", "1", "--quiet")
    assert "| dexart/laptop | point_cloud | 0.0 | none | 1 |" in shown
    # Without the plugin the env is unknown, and the message lists what is known.
    env.pop("CDP_ENV_PLUGINS")
    proc = subprocess.run([sys.executable, "-m", "cdp.cli", "collect", "--env", "dexart/laptop", "--out",
                           str(tmp_path / "x")], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 2 and "unknown env 'dexart/laptop'" in proc.stderr


def test_metaworld_envs_sharing_a_benchmark_step_as_gym_make_builds_them_and_apart():
    """Envs of one task and seed share MetaWorld's MT1 benchmark (its goal layouts): each still steps exactly as
    ``gym.make("Meta-World/MT1", ...)``'s env does, and stepping one leaves the other as it was."""
    import warnings

    import gymnasium as gym
    import metaworld  # noqa: F401  (registers the Meta-World/* ids)
    import numpy as np

    from cdp.envs.metaworld import MetaWorldObservations, make_metaworld_gym

    def run(env, actions, resets=(0, 7)):
        out = []
        for k, a in enumerate(actions):
            if k in resets:
                obs, _ = env.reset(seed=5) if k == 0 else env.reset()
                out.append(obs["observation"])
            obs, reward, *_ = env.step(a)
            out += [obs["observation"], np.array([reward])]
        return np.concatenate(out)

    actions = np.random.default_rng(0).uniform(-1, 1, (14, 4)).astype(np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = MetaWorldObservations(gym.make("Meta-World/MT1", env_name="reach-v3", seed=3, disable_env_checker=True))
    a, b = make_metaworld_gym("reach", seed=3), make_metaworld_gym("reach", seed=3)
    expected = run(ref, actions)
    a.reset(seed=5)
    for act in actions[::-1]:  # a moves and changes its layout while b has not started
        a.step(act)
    a.reset()
    np.testing.assert_array_equal(run(b, actions), expected)
    np.testing.assert_array_equal(run(a, actions), expected)
    other = make_metaworld_gym("reach", seed=4)
    assert not np.array_equal(run(other, actions), expected)  # another seed: other layouts


def test_every_reliable_metaworld_task_is_registered_and_steps(monkeypatch, request):
    import json
    from pathlib import Path

    import metaworld

    import cdp.envs.metaworld as mw

    # Each task's MT1 benchmark samples 50 goal layouts (~3 s a task); two are enough to build and step it.
    monkeypatch.setattr(metaworld, "_N_GOALS", 2)
    mw._mt1.cache_clear()
    request.addfinalizer(mw._mt1.cache_clear)  # the 2-goal benchmarks must not serve later tests

    table = json.loads((Path(mw.__file__).with_name("metaworld_experts.json")).read_text())
    reliable = {r["task"] for r in table["tasks"] if r["successes"] >= table["reliable"] * r["seeds"]}
    assert len(table["tasks"]) == 50 and reliable <= set(METAWORLD_TASKS)
    unreliable = {r["task"] for r in table["tasks"]} - reliable - set(PAPER_TASKS)
    assert not unreliable & set(METAWORLD_TASKS), "a task whose expert is unreliable is not listed"
    for task in sorted(set(METAWORLD_TASKS) - set(PAPER_TASKS)):
        env = make_env(f"metaworld/{task}", obs="state", max_steps=2)
        td = env.rollout(2, make_expert(f"metaworld/{task}"))
        assert td["observation"].shape == (2, 2, 39) and td["action"].shape == (2, 4), task
        env.close()


def test_farthest_point_sampling_by_fpsample_gives_the_points_of_the_plain_loop():
    from cdp.envs.mujoco_views import farthest_point_sample

    def loop(points, n):  # the algorithm it replaces: start at the first point, take the farthest each time
        chosen, dist, idx = [], torch.full((points.shape[0],), float("inf")), 0
        for _ in range(n):
            chosen.append(idx)
            dist = torch.minimum(dist, (points - points[idx]).pow(2).sum(-1))
            idx = int(dist.argmax())
        return points[torch.tensor(chosen)]

    g = torch.Generator().manual_seed(0)
    for N, n in ((5000, 512), (700, 128), (129, 128)):
        pts = torch.rand(N, 3, generator=g) * torch.tensor([1.1, 0.8, 0.6])
        assert torch.equal(farthest_point_sample(pts, n), loop(pts, n)), (N, n)
    few = torch.rand(5, 3, generator=g)
    assert torch.equal(farthest_point_sample(few, 8), few[torch.arange(8) % 5])   # padded by repeating
