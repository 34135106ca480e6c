"""ManiSkill3 tasks as TorchRL envs: state, image or point-cloud observations, one or many envs.

``ManiSkillEnv`` wraps a ManiSkill3 ``BaseEnv`` directly (no gymnasium wrappers in between),
batched as ManiSkill simulates it: ``num_envs=1`` on the PhysX CPU backend gives an env of
batch size ``[]`` like MetaWorld's; ``num_envs=N`` (the GPU backend) gives batch ``[N]`` with
per-env resets through TorchRL's ``"_reset"`` mask. On a CPU, many envs go through
``ParallelEnv`` instead (one process each).

Keys, the same as the MetaWorld envs give:

- ``"observation"``: ManiSkill's flat state (``obs="state"``);
- ``"agent_pos"``: every arm's joint positions (9 per Panda: 7 joints, 2 fingers), beside
  ``"pixels"`` and ``"point_cloud"``;
- ``"pixels"``: ``uint8 [3, H, W]`` from the task's camera (``image_size``, 64 by default);
- ``"point_cloud"``: ``[num_points, 3]`` world-frame points: the camera's depth unprojected
  by ManiSkill, cut to the task's workspace box (table and background dropped), then
  farthest-point sampled (128 by default; the paper's degraded setting uses 64);
- ``"expert_state"``: arms and objects for the scripted experts, never a policy input;
- ``"success"``: the task's success flag of the step.

Tasks: ``maniskill/pick-cube`` (``PickCube-v1``, the paper's real-world "Collecting Objects"
stand-in), ``maniskill/stack-cube`` (``StackCube-v1``, "Stacking Cubes"), and RoboFactory's
two-arm tasks as ``robofactory/lift-barrier`` and ``robofactory/place-food``
(:mod:`cdp.envs.robofactory`). All use joint-position control (``pd_joint_pos``): an action is
7 joint targets and a gripper command in [-1, 1] per arm, arms concatenated in order.
"""
from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from .metaworld import farthest_point_sample
from .vulkan import import_sapien

__all__ = ["ManiSkillEnv", "MANISKILL_TASKS", "ROBOFACTORY_TASKS", "make_maniskill_env",
           "batched_farthest_point_sample"]

# Our name -> (ManiSkill id, objects for expert_state, default episode cap)
MANISKILL_TASKS = {"pick-cube": "PickCube-v1", "stack-cube": "StackCube-v1"}
ROBOFACTORY_TASKS = {"lift-barrier": "LiftBarrier-cdp-v1", "place-food": "PlaceFood-cdp-v1"}
# Point clouds of the single-arm tasks are cut to this box (world frame, metres): above the
# table top, in front of the robot (its base is at x = -0.615).
SINGLE_ARM_WORKSPACE = ((-0.35, -0.35, 0.005), (0.35, 0.35, 0.5))


def _agents(base):
    return list(base.agent.agents) if hasattr(base.agent, "agents") else [base.agent]


def _objects(base) -> list[torch.Tensor]:
    """The task's object poses (and goal) for ``expert_state``, after the arms."""
    if hasattr(base, "_object_state"):
        return list(base._object_state().values())
    if hasattr(base, "cubeA"):  # StackCube-v1: A is picked and put on B
        return [base.cubeA.pose.raw_pose, base.cubeB.pose.raw_pose]
    if hasattr(base, "goal_site"):  # PickCube-v1
        return [base.cube.pose.raw_pose, base.goal_site.pose.p]
    raise ValueError(f"no expert_state layout for {type(base).__name__}")


def batched_farthest_point_sample(points: torch.Tensor, valid: torch.Tensor, n: int) -> torch.Tensor:
    """``n`` points of each cloud by farthest-point sampling over its ``valid`` points: (B, n, 3).

    All clouds at once (one loop of ``n`` steps on whatever device the points are on, so a GPU
    batch of envs stays on the GPU); each starts from its first valid point, as
    :func:`cdp.envs.metaworld.farthest_point_sample` does for one cloud and with the same result.
    A cloud with fewer than ``n`` valid points repeats its points; one with none gives zeros.
    """
    # Valid points first, in their order, and the rest cut off: the loop then runs over a few
    # thousand points per cloud, not every pixel of the camera.
    keep = int(valid.sum(1).max()) if valid.numel() else 0
    order = torch.argsort((~valid).to(torch.int8), dim=1, stable=True)[:, :max(keep, 1)]
    points = torch.gather(points, 1, order[..., None].expand(-1, -1, 3))
    valid = torch.gather(valid, 1, order)
    B, P, _ = points.shape
    rows = torch.arange(B, device=points.device)
    dist = torch.where(valid, torch.inf, -torch.inf)                             # (B, P)
    idx = valid.float().argmax(1)                                                # (B,) first valid
    chosen = torch.empty(B, n, dtype=torch.long, device=points.device)
    for i in range(n):
        chosen[:, i] = idx
        d = (points - points[rows, idx][:, None]).pow(2).sum(-1)                 # (B, P)
        dist = torch.where(valid, torch.minimum(dist, d), dist)
        idx = dist.argmax(1)
    out = points[rows[:, None], chosen]                                          # (B, n, 3)
    few = valid.sum(1)
    if bool((few < n).any()):  # pad as farthest_point_sample does: the points in order, repeated
        for b in (few < n).nonzero().reshape(-1).tolist():
            pts = points[b][valid[b]]
            out[b] = pts[torch.arange(n, device=points.device) % len(pts)] if len(pts) else 0
    return out


class ManiSkillEnv(EnvBase):
    """A ManiSkill3 task as a TorchRL env with cdp's observation keys.

    Args:
        env_id: a ManiSkill id (``"PickCube-v1"``, ``"LiftBarrier-cdp-v1"``), or a ManiSkill env
            made already (its ``num_envs`` and observation mode are used as they are).
        obs: ``"state"``, ``"pixels"`` or ``"point_cloud"``.
        num_envs: envs ManiSkill simulates at once (more than 1 needs ``sim_backend="physx_cuda"``).
        image_size: camera resolution for ``pixels``.
        num_points: points per cloud after farthest-point sampling.
        depth_size: camera resolution for ``point_cloud``.
        terminate_on_success: end an episode at its first success (evaluation).
        sim_backend: ``"physx_cpu"``, ``"physx_cuda"`` or ``"auto"`` (CPU for one env).
        device: where the returned tensors live.
        seed: seeds every reset's layout (each reset draws its episode seed from it).

    Example:
        >>> env = ManiSkillEnv("PickCube-v1", obs="state")
        >>> td = env.rollout(3)
        >>> td["observation"].shape[-1] > 0, td["next", "success"].shape, td["action"].shape
        (True, torch.Size([3, 1]), torch.Size([3, 8]))
    """

    def __init__(self, env_id: str, obs: str = "state", num_envs: int = 1, image_size: int = 64,
                 num_points: int = 128, depth_size: int = 128, terminate_on_success: bool = False,
                 sim_backend: str = "auto", device="cpu", seed: int = 0, workspace=None, **kwargs):
        if obs not in ("state", "pixels", "point_cloud"):
            raise ValueError(f"obs must be 'state', 'pixels' or 'point_cloud', got {obs!r}")
        if isinstance(env_id, str):
            self._env = self._make(env_id, obs, num_envs, image_size, depth_size, sim_backend, **kwargs)
        else:  # an env made already (ManiSkill's BaseEnv, in the observation mode ``obs`` needs)
            self._env = getattr(env_id, "unwrapped", env_id)
            num_envs = int(self._env.num_envs)
            env_id = type(self._env).__name__
        batch = torch.Size([num_envs]) if num_envs > 1 else torch.Size([])
        super().__init__(device=device, batch_size=batch)
        self.env_id, self.obs_type, self.num_envs = env_id, obs, num_envs
        self.num_points, self.terminate_on_success = num_points, terminate_on_success
        base = self._env
        self._agents = _agents(base)
        self._uids = list(base.agent.agents_dict) if len(self._agents) > 1 else None
        self.workspace = torch.tensor(workspace or getattr(base, "workspace", SINGLE_ARM_WORKSPACE))
        self._rng = np.random.default_rng(seed)
        self._make_specs()

    @staticmethod
    def _make(env_id, obs, num_envs, image_size, depth_size, sim_backend, **kwargs):
        import_sapien()
        import gymnasium as gym
        import mani_skill.envs  # noqa: F401  (registers ManiSkill's tasks)

        from . import robofactory  # noqa: F401  (registers the rebuilt RoboFactory tasks)

        mode = {"state": "state", "pixels": "rgb", "point_cloud": "pointcloud"}[obs]
        size = image_size if obs == "pixels" else depth_size
        if obs != "state":
            kwargs.setdefault("sensor_configs", {"width": size, "height": size})
        if sim_backend == "auto":
            sim_backend = "physx_cpu" if num_envs == 1 else "physx_cuda"
        if num_envs > 1 and sim_backend == "physx_cpu":
            raise ValueError(f"num_envs={num_envs} needs sim_backend='physx_cuda' (a GPU); on a CPU run many "
                             "envs through torchrl's SerialEnv or ParallelEnv of single envs")
        if sim_backend == "physx_cuda" and not torch.cuda.is_available():
            raise ValueError("sim_backend='physx_cuda' needs a CUDA GPU, and torch sees none")
        made = gym.make(env_id, obs_mode=mode, control_mode="pd_joint_pos", num_envs=num_envs,
                        sim_backend=sim_backend, render_backend="none" if obs == "state" else "cpu",
                        reward_mode="sparse", **kwargs)
        return made.unwrapped  # ManiSkill's own wrappers (time limit, ...) are TorchRL's job here

    # ---- specs -------------------------------------------------------------------------
    def _make_specs(self):
        space = self._env.single_action_space
        spaces = [space[u] for u in self._uids] if self._uids else [space]
        low = torch.as_tensor(np.concatenate([s.low for s in spaces]), dtype=torch.float32)
        high = torch.as_tensor(np.concatenate([s.high for s in spaces]), dtype=torch.float32)
        self._action_dims = [s.shape[0] for s in spaces]
        b = self.batch_size
        self.action_spec = Bounded(low.expand(*b, -1), high.expand(*b, -1), shape=(*b, low.shape[0]),
                                   device=self.device)
        td = self._observe(self._env.reset(seed=int(self._rng.integers(2**31)))[0])
        obs_spec = {}
        for key, value in td.items():
            shape = value.shape
            if value.dtype == torch.bool:
                obs_spec[key] = Categorical(2, shape=shape, dtype=torch.bool, device=self.device)
            elif value.dtype == torch.uint8:
                obs_spec[key] = Bounded(0, 255, shape=shape, dtype=torch.uint8, device=self.device)
            else:
                obs_spec[key] = Unbounded(shape=shape, dtype=value.dtype, device=self.device)
        self.observation_spec = Composite(obs_spec, shape=b, device=self.device)
        self.reward_spec = Unbounded(shape=(*b, 1), device=self.device)
        done = Categorical(2, shape=(*b, 1), dtype=torch.bool, device=self.device)
        self.done_spec = Composite(done=done, terminated=done.clone(), truncated=done.clone(), shape=b,
                                   device=self.device)

    # ---- observations ------------------------------------------------------------------
    def _cloud(self, xyzw: torch.Tensor) -> torch.Tensor:
        pts = xyzw[..., :3].float()
        low, high = self.workspace.to(pts.device)
        keep = (xyzw[..., 3] > 0) & ((pts >= low) & (pts <= high)).all(-1)
        return batched_farthest_point_sample(pts, keep, self.num_points)

    def _observe(self, raw, info=None) -> TensorDict:
        base = self._env
        joints = [a.robot.get_qpos() for a in self._agents]
        qpos = torch.cat(joints, -1).float()
        arms = []
        for a, q in zip(self._agents, joints):
            arms += [q, a.tcp.pose.raw_pose, a.robot.pose.raw_pose]
        out = {"expert_state": torch.cat(arms + _objects(base), -1).double()}
        if self.obs_type == "state":
            out["observation"] = raw.float()
        else:
            out["agent_pos"] = qpos
        if self.obs_type == "pixels":
            cam = next(iter(raw["sensor_data"].values()))
            out["pixels"] = cam["rgb"].permute(0, 3, 1, 2).contiguous()
        elif self.obs_type == "point_cloud":
            out["point_cloud"] = self._cloud(raw["pointcloud"]["xyzw"])
        success = base.evaluate()["success"] if info is None else info["success"]
        out["success"] = success.reshape(-1, 1).bool()
        td = TensorDict({k: v.to(self.device) for k, v in out.items()}, batch_size=[self.num_envs])
        return td if self.num_envs > 1 else td[0]

    # ---- EnvBase -----------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        options = {}
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is not None and self.num_envs > 1 and not bool(mask.all()):
            options["env_idx"] = mask.reshape(-1).nonzero().squeeze(-1).to(self._env.device)
            seed = None
        else:
            seed = [int(s) for s in self._rng.integers(2**31, size=self.num_envs)]
            seed = seed[0] if self.num_envs == 1 else seed
        raw, _ = self._env.reset(seed=seed, options=options)
        td = self._observe(raw)
        done = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        td.update({"done": done, "terminated": done.clone(), "truncated": done.clone()})
        return td

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").reshape(self.num_envs, -1).to(self._env.device)
        if self._uids:
            action = dict(zip(self._uids, action.split(self._action_dims, dim=-1)))
        raw, reward, _, _, info = self._env.step(action)
        td = self._observe(raw, info)
        success = td["success"]
        terminated = success.clone() if self.terminate_on_success else torch.zeros_like(success)
        td.update({"reward": torch.as_tensor(reward, dtype=torch.float32).reshape(success.shape).to(self.device),
                   "done": terminated.clone(), "terminated": terminated, "truncated": torch.zeros_like(success)})
        return td

    def _set_seed(self, seed: int | None):
        self._rng = np.random.default_rng(seed)

    def render_frame(self) -> np.ndarray:
        """A (H, W, 3) uint8 frame of the first env from the task's human-view camera."""
        return self._env.render_rgb_array()[0].cpu().numpy()

    def close(self, *, raise_if_closed: bool = True):
        self._env.close()
        super().close(raise_if_closed=raise_if_closed)


def make_maniskill_env(task: str, obs: str = "state", seed: int = 0, terminate_on_success: bool = False,
                       **kwargs) -> ManiSkillEnv:
    tasks = {**MANISKILL_TASKS, **ROBOFACTORY_TASKS}
    if task not in tasks:
        raise ValueError(f"unknown ManiSkill task {task!r}; known: {', '.join(tasks)}")
    return ManiSkillEnv(tasks[task], obs=obs, seed=seed, terminate_on_success=terminate_on_success, **kwargs)


# ---- experts ---------------------------------------------------------------------------------
def _pick_cube_script(s):
    """ManiSkill's PickCube solution as a script: reach 5 cm above, grasp, carry to the goal."""
    from .planning import CLOSED, shifted, top_down_grasp

    cube, goal = s.objects(1)[0], s.tail(3)
    grasp = top_down_grasp(cube[:3], cube[3:], s.arm(0).tcp)
    yield from s.move(shifted(grasp, [0, 0, 0.05]))
    yield from s.move(grasp)
    yield from s.gripper(CLOSED)
    yield from s.move(np.concatenate([goal, grasp[3:]]))
    yield from s.hold(10)


def _stack_cube_script(s):
    """ManiSkill's StackCube solution as a script: pick A, lift, put it on B, let go, back off."""
    from .planning import CLOSED, OPEN, shifted, top_down_grasp

    a, b = s.objects(2)
    grasp = top_down_grasp(a[:3], a[3:], s.arm(0).tcp)
    yield from s.move(shifted(grasp, [0, 0, 0.05]))
    yield from s.move(grasp)
    yield from s.gripper(CLOSED)
    yield from s.move(shifted(grasp, [0, 0, 0.1]))
    b = s.objects(2)[1]
    above = np.concatenate([b[:3] + [0, 0, 0.04 + 0.005], grasp[3:]])
    yield from s.move(above)
    yield from s.gripper(OPEN, steps=10)
    yield from s.move(shifted(above, [0, 0, 0.08]))
    yield from s.hold(10)


_SINGLE_ARM_BASE = (-0.615, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)


def make_maniskill_expert(task: str):
    """The scripted motion-planning expert of ``maniskill/<task>`` (reads ``"expert_state"``)."""
    from .planning import PlanningExpert

    scripts = {"pick-cube": _pick_cube_script, "stack-cube": _stack_cube_script}
    if task not in scripts:
        raise ValueError(f"no expert for maniskill/{task!r}")
    return PlanningExpert(scripts[task], [_SINGLE_ARM_BASE])


def make_robofactory_expert(task: str):
    """The two-arm scripted expert of ``robofactory/<task>`` (one mplib planner per arm)."""
    from .planning import PlanningExpert
    from .robofactory import ARM_BASES, lift_barrier_script, place_food_script

    scripts = {"lift-barrier": lift_barrier_script, "place-food": place_food_script}
    if task not in scripts:
        raise ValueError(f"no expert for robofactory/{task!r}")
    bases = []
    for pos, yaw in ARM_BASES:
        bases.append(np.concatenate([pos, [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]]))
    return PlanningExpert(scripts[task], bases)
