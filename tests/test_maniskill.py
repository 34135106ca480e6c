"""ManiSkill3 and the RoboFactory rebuilds: envs in every observation type, experts, batched
collection with CDPActor, the CLI end to end on lift-barrier, and the missing-Vulkan message."""
import os
import subprocess
import sys

import pytest
import torch

from helpers import TINY

from cdp.cli import main as cli
from cdp.envs import default_max_steps, eval_max_steps, list_envs, make_env, make_expert

TASKS = ["robofactory/lift-barrier", "robofactory/place-food", "maniskill/pick-cube", "maniskill/stack-cube"]
# Per frame: the arms' joints (9 per Panda) beside images and clouds; the action is 8 per arm.
ARMS = {"robofactory/lift-barrier": 2, "robofactory/place-food": 2, "maniskill/pick-cube": 1,
        "maniskill/stack-cube": 1}


def test_registry_lists_the_maniskill_tasks_with_their_caps():
    for name in TASKS:
        assert name in list_envs()
    assert default_max_steps("robofactory/place-food") > default_max_steps("robofactory/lift-barrier")
    assert default_max_steps("metaworld/reach") == 200
    # Evaluation runs RoboFactory's own episode lengths, longer than the demonstrations' caps.
    import gymnasium as gym

    import cdp.envs.robofactory  # noqa: F401  (registers the gym ids)

    for task, gym_id in (("lift-barrier", "LiftBarrier-cdp-v1"), ("place-food", "PlaceFood-cdp-v1")):
        name = f"robofactory/{task}"
        assert eval_max_steps(name, collected=default_max_steps(name)) == gym.spec(gym_id).max_episode_steps
        assert eval_max_steps(name) > default_max_steps(name)
    assert eval_max_steps("maniskill/pick-cube", collected=90) == 90


@pytest.mark.parametrize("obs", ["state", "pixels", "point_cloud"])
@pytest.mark.parametrize("name", TASKS)
def test_env_resets_and_steps_with_the_keys_the_policy_reads(name, obs):
    env = make_env(name, obs=obs, max_steps=3, seed=7, **({"image_size": 32} if obs == "pixels" else {}))
    try:
        td = env.rollout(3)
        arms = ARMS[name]
        assert td["action"].shape == (3, 8 * arms)
        assert td["next", "success"].shape == (3, 1) and td["next", "success"].dtype == torch.bool
        assert bool(td["next", "truncated"][-1])  # the step cap
        if obs == "state":
            assert td["observation"].shape[:2] == (3, 2) and td["observation"].dtype == torch.float32
            assert "agent_pos" not in td.keys()
        else:
            assert td["agent_pos"].shape == (3, 2, 9 * arms)
        if obs == "pixels":
            assert td["pixels"].shape == (3, 2, 3, 32, 32) and td["pixels"].dtype == torch.uint8
            assert td["pixels"].float().std() > 5  # a scene, not a blank frame
        if obs == "point_cloud":
            pc = td["point_cloud"]
            assert pc.shape == (3, 2, 128, 3)
            low, high = env.base_env.workspace
            assert bool(((pc >= low - 1e-4) & (pc <= high + 1e-4)).all())  # cut to the workspace
            assert torch.unique(pc[0, -1], dim=0).shape[0] > 100  # distinct points, not padding
        # The same seed gives the same first observation, another seed another layout.
        key = {"state": "observation", "pixels": "agent_pos", "point_cloud": "point_cloud"}[obs]
        env.set_seed(7)
        first = env.reset()
        env.set_seed(7)
        again = env.reset()
        torch.testing.assert_close(first["expert_state"], again["expert_state"])
        torch.testing.assert_close(first[key], again[key])
        env.set_seed(8)
        assert (env.reset()["expert_state"] - first["expert_state"]).abs().max() > 1e-3
    finally:
        env.close()


@pytest.mark.parametrize("name", TASKS)
def test_expert_succeeds_on_fixed_seeds(name):
    env = make_env(name, obs="state", max_steps=default_max_steps(name))
    expert = make_expert(name)
    try:
        for seed in (0, 1):
            env.set_seed(seed)
            td = env.rollout(default_max_steps(name), expert)
            assert bool(td["next", "success"].any()), f"{name} expert failed on seed {seed}"
            assert expert.failures == 0
    finally:
        env.close()


def test_cdp_actor_in_a_collector_over_envs_that_end_at_different_times(small_config):
    from torchrl.collectors import Collector
    from torchrl.envs import SerialEnv

    from cdp import CausalDiffusionPolicy
    from cdp.actor import CDPActor

    # Two lift-barrier envs with different episode caps: their resets fall on different frames.
    caps = (5, 8)
    env = SerialEnv(2, [lambda c=c: make_env("robofactory/lift-barrier", obs="point_cloud", max_steps=c, seed=c)
                        for c in caps])
    policy = CausalDiffusionPolicy.from_specs(env.observation_spec, env.action_spec, small_config)
    actor = CDPActor(policy)
    collector = Collector(env, actor, frames_per_batch=2 * 12, total_frames=2 * 12,
                          auto_register_policy_transforms=True)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    batch = batch.reshape(2, -1)
    for i, cap in enumerate(caps):
        steps = batch["next", "step_count"][i].reshape(-1).tolist()
        # Each env counts up to its own cap, then starts again from 1 after its own reset.
        assert steps[:cap + 1] == list(range(1, cap + 1)) + [1], (i, steps)
        done = batch["next", "done"][i].reshape(-1)
        assert done.nonzero().reshape(-1).tolist()[0] == cap - 1
        # The actor's step counter restarts at each env's own reset (a frame holds the state after its action).
        assert int(batch["cdp", "step"][i, cap]) == 1 and int(batch["cdp", "step"][i, cap - 1]) == cap
        assert torch.isfinite(batch["action"][i]).all()
    assert not torch.equal(batch["next", "done"][0], batch["next", "done"][1])


def test_collect_train_eval_on_lift_barrier_through_the_cli(tmp_path, capsys):
    data, run = tmp_path / "data", tmp_path / "run"
    assert cli(["collect", "--env", "robofactory/lift-barrier", "--obs", "point_cloud", "--episodes", "1",
                "--num-points", "64", "--out", str(data), "--quiet"]) == 0
    assert "expert success 100%" in capsys.readouterr().out
    assert cli(["train", "--data", str(data), "--out", str(run), "--steps", "3", "--eval-episodes", "0",
                "--quiet", "--set", *TINY]) == 0
    assert cli(["eval", "--checkpoint", str(run / "checkpoint.pt"), "--episodes", "1", "--max-steps", "6",
                "--quiet", "--json", str(tmp_path / "e.json")]) == 0
    assert "| robofactory/lift-barrier | point_cloud | 0.0 | none | 1 |" in capsys.readouterr().out


def test_missing_vulkan_is_one_line_naming_the_fix(tmp_path):
    env = {**os.environ, "VK_ICD_FILENAMES": str(tmp_path / "none.json")}
    proc = subprocess.run([sys.executable, "-m", "cdp.cli", "collect", "--env", "robofactory/lift-barrier",
                           "--episodes", "1", "--out", str(tmp_path / "d")], capture_output=True, text=True,
                          timeout=300, env=env)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.startswith("cdp: error:")]
    assert len(lines) == 1 and "no Vulkan device" in lines[0] and "make vulkan" in lines[0], proc.stderr
    assert not (tmp_path / "d").exists()


@pytest.mark.slow
def test_cdp_actor_over_maniskill_envs_through_torchrl_ray_collector(small_config):
    """TorchRL's Ray backend runs CDPActor over the ManiSkill envs unchanged (a local cluster of 2 workers)."""
    import functools
    import shutil
    import tempfile

    ray = pytest.importorskip("ray", reason="Ray is the [ray] extra")
    from torchrl.collectors.distributed import RayCollector

    from cdp import CausalDiffusionPolicy
    from cdp.actor import CDPActor

    make = functools.partial(make_env, "robofactory/lift-barrier", obs="state", max_steps=6)
    probe = make()
    policy = CausalDiffusionPolicy.from_specs(probe.observation_spec, probe.action_spec, small_config)
    probe.close()
    actor = CDPActor(policy)
    temp = tempfile.mkdtemp(prefix="cdp-ray-", dir="/tmp")
    collector = RayCollector(
        [make, make], actor, frames_per_batch=12, total_frames=24, num_collectors=2, sync=False,
        collector_kwargs={"auto_register_policy_transforms": True},
        # Ray's socket paths must stay under 107 bytes: a short temporary folder, not pytest's.
        ray_init_config={"num_cpus": 2, "include_dashboard": False, "_temp_dir": temp,
                         "runtime_env": {"env_vars": {"OMP_NUM_THREADS": "1"}}},
        remote_configs={"num_cpus": 1, "memory": 2 * 1024**3, "object_store_memory": 256 * 1024**2})
    try:
        batches = [b for b in collector.iterator()]  # not list(): RayCollector has no __len__ in torchrl 0.14
    finally:
        collector.shutdown()
        ray.shutdown()
        shutil.rmtree(temp, ignore_errors=True)
    assert sum(b.numel() for b in batches) >= 24
    for b in batches:
        b = b.reshape(-1)
        steps = b["next", "step_count"].reshape(-1).tolist()
        assert max(steps) <= 6 and steps.count(1) >= 2  # episodes capped at 6, reset on the worker
        assert b["action"].shape[-1] == 16 and torch.isfinite(b["action"]).all()
        assert ("cdp", "action_history") in b.keys(True)  # the actor's state travelled with the frames


def test_batched_farthest_point_sampling_equals_the_one_cloud_version():
    from cdp.envs.maniskill import batched_farthest_point_sample
    from cdp.envs.metaworld import farthest_point_sample

    g = torch.Generator().manual_seed(0)
    pts = torch.rand(3, 2000, 3, generator=g)
    valid = torch.rand(3, 2000, generator=g) > 0.6
    valid[2] = False
    valid[2, 100:140] = True  # fewer valid points than asked for: padded by repetition
    out = batched_farthest_point_sample(pts, valid, 64)
    for b in range(3):
        assert torch.equal(out[b], farthest_point_sample(pts[b][valid[b]], 64))


class _FakeBatchedManiSkill:
    """What ManiSkillEnv reads of a GPU-batched ManiSkill env, for N envs on a CPU: per-env resets
    (``options={"env_idx": ...}``), batched tensors, success when an env's own counter reaches its goal."""

    def __init__(self, num_envs=4, goals=(3, 5, 4, 7)):
        import gymnasium as gym
        import numpy as np
        from types import SimpleNamespace

        self.num_envs, self.device, self.goals = num_envs, torch.device("cpu"), torch.tensor(goals)
        self.single_action_space = gym.spaces.Box(-1, 1, (8,), np.float32)
        self.count = torch.zeros(num_envs, dtype=torch.long)
        self.resets = []
        pose = lambda: SimpleNamespace(raw_pose=torch.zeros(num_envs, 7))  # noqa: E731
        robot = SimpleNamespace(get_qpos=lambda: self.count[:, None].float().expand(-1, 9), pose=pose())
        self.agent = SimpleNamespace(robot=robot, tcp=SimpleNamespace(pose=pose()))

    def _object_state(self):
        return {"thing": self.count[:, None].float().expand(-1, 7)}

    def evaluate(self):
        return {"success": self.count >= self.goals}

    def _obs(self):
        return torch.stack([self.count.float(), self.goals.float()], -1)

    def reset(self, seed=None, options=None):
        idx = (options or {}).get("env_idx", torch.arange(self.num_envs))
        self.resets.append(idx.tolist())
        self.count[idx] = 0
        return self._obs(), {}

    def step(self, action):
        assert action.shape == (self.num_envs, 8)
        self.count += 1
        success = self.evaluate()["success"]
        return self._obs(), success.float(), success, torch.zeros_like(success), {"success": success}

    def close(self):
        pass


def test_a_maniskill_batch_resets_each_env_on_its_own_in_a_collector(small_config):
    """The GPU route's plumbing (one ManiSkill scene of N envs, batch [N], resets by "_reset"), on a CPU."""
    from torchrl.collectors import Collector
    from torchrl.envs import Compose, InitTracker, StepCounter, TransformedEnv

    from cdp import CausalDiffusionPolicy
    from cdp.actor import CDPActor
    from cdp.envs import FrameStack
    from cdp.envs.maniskill import ManiSkillEnv

    fake = _FakeBatchedManiSkill()
    base = ManiSkillEnv(fake, obs="state", terminate_on_success=True)
    assert base.batch_size == (4,) and base.action_spec.shape == (4, 8)
    env = TransformedEnv(base, Compose(FrameStack({"observation": (2,)}, 2), StepCounter(50), InitTracker()))
    policy = CausalDiffusionPolicy.from_specs(env.observation_spec, env.action_spec, small_config)
    collector = Collector(env, CDPActor(policy), frames_per_batch=4 * 16, total_frames=4 * 16,
                          auto_register_policy_transforms=True)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    done = batch["next", "done"].reshape(4, -1)
    for i, goal in enumerate(fake.goals.tolist()):
        ends = done[i].nonzero().reshape(-1).tolist()
        assert ends[:2] == [goal - 1, 2 * goal - 1], (i, ends)  # each env ends at its own goal, again and again
        steps = batch["next", "step_count"][i].reshape(-1).tolist()
        assert steps[:goal + 1] == list(range(1, goal + 1)) + [1]
        assert int(batch["cdp", "step"][i, goal]) == 1  # the actor's state restarted with the env (post-action)
    # Resets went to the finished envs only, never to the whole batch after the first ones (the spec
    # probe and the collector's start).
    assert fake.resets[:2] == [[0, 1, 2, 3]] * 2, fake.resets[:6]
    partial = fake.resets[2:]
    assert all(len(r) < 4 for r in partial) and [0] in partial and [3] in partial, fake.resets


def test_farthest_point_samples_of_fewer_points_are_prefixes():
    """What lets the degraded study cut 64-point clouds from Table 1's 128-point demonstrations."""
    from cdp.envs.maniskill import batched_farthest_point_sample

    g = torch.Generator().manual_seed(1)
    pts = torch.rand(4, 3000, 3, generator=g)
    valid = torch.rand(4, 3000, generator=g) > 0.5
    assert torch.equal(batched_farthest_point_sample(pts, valid, 128)[:, :64],
                       batched_farthest_point_sample(pts, valid, 64))
