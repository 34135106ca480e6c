"""MetaWorld tasks (v3, metaworld 3.1.1) with state, image or point-cloud observations.

Keys, the same for every task:

- ``"observation"``: the 39-d MetaWorld state, goal visible (``obs="state"``);
- ``"agent_pos"``: hand position and gripper opening, 4-d (``pixels`` and
  ``point_cloud``, as 3D Diffusion Policy pairs the cloud with robot state);
- ``"pixels"``: ``uint8 [3, H, W]`` (``obs="pixels"``);
- ``"point_cloud"``: ``[N, 3]`` world-frame points (``obs="point_cloud"``);
- ``"expert_state"``: the full state for the scripted expert, never a policy input;
- ``"success"``: MetaWorld's success flag of the step.
"""
from __future__ import annotations

import functools
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np
import torch

__all__ = ["METAWORLD_TASKS", "PAPER_TASKS", "reliable_tasks", "MetaWorldObservations", "WORKSPACE", "unproject_depth", "farthest_point_sample"]

# The paper's four MetaWorld tasks; the registry lists every task whose expert is reliable
# (``metaworld_experts.json``, measured by ``benchmarks/metaworld_experts.py``).
PAPER_TASKS = ("bin-picking", "box-close", "disassemble", "reach")


def reliable_tasks() -> tuple:
    """The MetaWorld tasks whose scripted expert succeeded in >= 90 % of held-out seeds."""
    import json
    from pathlib import Path

    table = Path(__file__).with_name("metaworld_experts.json")
    if not table.is_file():
        return PAPER_TASKS
    data = json.loads(table.read_text())
    ok = [r["task"] for r in data["tasks"] if r["successes"] >= data["reliable"] * r["seeds"]]
    return tuple(sorted(set(ok) | set(PAPER_TASKS)))


METAWORLD_TASKS = reliable_tasks()
# The workspace a cloud is cropped to (world frame, metres): above the table
# top (z = 0), around the reachable area in front of the robot.
WORKSPACE = {
    "default": ((-0.55, 0.25, 0.005), (0.55, 1.05, 0.6)),
}


from .mujoco_views import MujocoViews, farthest_point_sample, unproject_depth  # noqa: E402


class MetaWorldObservations(MujocoViews):
    """Turns a MetaWorld env's observation into the dict of keys above (rendering headless)."""

    def __init__(self, env, obs: str = "state", image_size: int = 84, num_points: int = 512,
                 camera: str = "corner2", workspace=None, depth_size: int = 128):
        # Depth is rendered finer than images: at 84 x 84 the crop keeps fewer than 512 distinct points.
        super().__init__(env, camera, image_size, depth_size, workspace or WORKSPACE["default"], num_points)
        if obs not in ("state", "pixels", "point_cloud"):
            raise ValueError(f"obs must be 'state', 'pixels' or 'point_cloud', got {obs!r}")
        self.obs_type = obs
        box = gym.spaces.Box
        spaces = {"expert_state": box(-np.inf, np.inf, (39,), np.float64),
                  "success": box(0, 1, (1,), np.bool_)}
        if obs == "state":
            spaces["observation"] = box(-np.inf, np.inf, (39,), np.float32)
        else:
            spaces["agent_pos"] = box(-np.inf, np.inf, (4,), np.float32)
        if obs == "pixels":
            spaces["pixels"] = box(0, 255, (3, image_size, image_size), np.uint8)
        if obs == "point_cloud":
            spaces["point_cloud"] = box(-np.inf, np.inf, (num_points, 3), np.float32)
        self.observation_space = gym.spaces.Dict(spaces)
        # MT1 draws each reset's task (its goal and object layout) from its 50 with replacement, so 50
        # demos hold ~32 distinct layouts. Draw them without replacement instead: a permutation of the
        # tasks, a fresh one when it runs out, seeded by the env's seed.
        self._tasks = next((e for e in _chain(env) if hasattr(e, "tasks") and hasattr(e, "toggle_sample_tasks_on_reset")),
                           None)
        if self._tasks is not None:
            self._tasks.toggle_sample_tasks_on_reset(False)
        self._order_rng, self._order, self._task, self._stepped = np.random.default_rng(0), [], None, True

    def upright(self, image: np.ndarray) -> np.ndarray:
        """The image as a person would hold the camera.

        Several MetaWorld cameras (``corner``, ``corner2``, ...) are mounted
        with a 180-degree roll: their image-up axis points down in the world.
        Those images are rotated by 180 degrees (rows and columns flipped).
        """
        base = self.env.unwrapped
        up = base.data.cam_xmat[base.model.camera(self.camera).id].reshape(3, 3)[:, 1]
        return np.ascontiguousarray(image[::-1, ::-1]) if up[2] < 0 else image

    def _observe(self, state, info):
        state = np.asarray(state, dtype=np.float64)
        out = {"expert_state": state, "success": np.array([bool(info.get("success", 0.0))], dtype=np.bool_)}
        if self.obs_type == "state":
            out["observation"] = state.astype(np.float32)
        else:
            out["agent_pos"] = state[:4].astype(np.float32)
        if self.obs_type == "pixels":
            img = self.upright(self._render(depth=False))
            out["pixels"] = np.ascontiguousarray(img.transpose(2, 0, 1))
        elif self.obs_type == "point_cloud":
            out["point_cloud"] = self.point_cloud()
        return out

    def step(self, action):
        self._stepped = True
        return super().step(action)

    def reset(self, **kwargs):
        if self._tasks is not None:
            if kwargs.get("seed") is not None:
                self._order_rng, self._order = np.random.default_rng(kwargs["seed"]), []
                self._stepped = True
            if self._stepped or self._task is None:  # a reset right after a reset (a collector's) keeps its layout
                if not self._order:
                    self._order = self._order_rng.permutation(len(self._tasks.tasks)).tolist()
                self._task = self._order.pop(0)
            self._tasks.unwrapped.set_task(self._tasks.tasks[self._task])
            self._stepped = False
        state, info = self.env.reset(**kwargs)
        # MT1 sets a new task at every reset, and with it a hidden goal: show it again.
        base = self.env.unwrapped
        base._partially_observable = False
        state = np.array(state, dtype=np.float64)
        state[-3:] = base._get_pos_goal()
        return self._observe(state, {}), info


def _chain(env):
    while env is not None:
        yield env
        env = getattr(env, "env", None)


@functools.lru_cache(maxsize=64)
def _mt1(name: str, seed: int):
    """MetaWorld's MT1 benchmark of a task: its 50 goal layouts, a function of (task, seed) alone. Building it
    resets a scratch env ~100 times (~2.5 s, half of a 60-step evaluation episode's cost), so every env made
    for the same task and seed in a process shares one (its tasks are immutable records)."""
    import warnings

    import metaworld

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return metaworld.MT1(name, seed=seed)


def make_metaworld_gym(task: str, obs: str = "state", seed: int = 0, terminate_on_success: bool = False,
                       **kwargs) -> gym.Env:
    import metaworld  # noqa: F401  (registers the Meta-World/* ids)

    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    if f"{task}-v3" not in ALL_V3_ENVIRONMENTS:
        raise ValueError(f"unknown MetaWorld task {task!r}; known: "
                         f"{', '.join(sorted(n.removesuffix('-v3') for n in ALL_V3_ENVIRONMENTS))}")
    import warnings

    from metaworld import _init_each_env

    name = f"{task}-v3"
    benchmark = _mt1(name, seed)
    # What gym.make("Meta-World/MT1", ...) builds, from the shared benchmark instead of a new one.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = _init_each_env(env_cls=benchmark.train_classes[name], tasks=list(benchmark.train_tasks), seed=seed,
                             num_tasks=1, terminate_on_success=terminate_on_success)
    return MetaWorldObservations(env, obs=obs, **kwargs)
