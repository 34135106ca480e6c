"""Adroit hammer and pen (gymnasium-robotics 1.4.2) with state, image or point-cloud observations.

Keys, as the MetaWorld envs give them:

- ``"observation"``: the suite's state vector (46-d hammer, 45-d pen), ``obs="state"``;
- ``"agent_pos"``: the hand's actuated joint positions (26 hammer, 24 pen), beside
  ``"pixels"`` (``uint8 [3, H, W]``, 84 x 84 by default) or ``"point_cloud"``;
- ``"point_cloud"``: 3D Diffusion Policy's Adroit recipe: depth from one camera, unprojected to
  the world, cut to a workspace box, farthest-point sampled (512 points by default). The camera
  is ``vil_camera`` for both tasks (DP3's for pen; its hammer camera ``top`` belongs to DP3's own
  assets, not to gymnasium-robotics' model); the box is ours, around the hand, tools and targets;
- ``"success"``: the suite's own success flag.

No scripted expert exists for these tasks: demonstrations are D4RL's expert datasets through
Minari (``cdp import --minari D4RL/hammer/expert-v2 --env adroit/hammer``), which needs a network.
"""
from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np
import torch

from .mujoco_views import MujocoViews

__all__ = ["ADROIT_TASKS", "AdroitObservations", "make_adroit_gym"]

ADROIT_TASKS = {"hammer": "AdroitHandHammer-v1", "pen": "AdroitHandPen-v1"}
# World-frame box (metres) that holds the hand, the tools and their targets, above the table.
WORKSPACE = ((-0.4, -0.55, 0.01), (0.4, 0.3, 0.6))


class AdroitObservations(MujocoViews):
    """Turns an Adroit env's observation into the dict of keys above (rendering headless)."""

    def __init__(self, env, obs: str = "state", image_size: int = 84, num_points: int = 512,
                 camera: str = "vil_camera", depth_size: int = 128, workspace=None):
        super().__init__(env, camera, image_size, depth_size, workspace or WORKSPACE, num_points)
        if obs not in ("state", "pixels", "point_cloud"):
            raise ValueError(f"obs must be 'state', 'pixels' or 'point_cloud', got {obs!r}")
        self.obs_type = obs
        base = env.unwrapped
        self.n_hand = int(base.model.nu)
        box = gym.spaces.Box
        spaces = {"success": box(0, 1, (1,), np.bool_)}
        if obs == "state":
            spaces["observation"] = box(-np.inf, np.inf, env.observation_space.shape, np.float32)
        else:
            spaces["agent_pos"] = box(-np.inf, np.inf, (self.n_hand,), np.float32)
        if obs == "pixels":
            spaces["pixels"] = box(0, 255, (3, image_size, image_size), np.uint8)
        if obs == "point_cloud":
            spaces["point_cloud"] = box(-np.inf, np.inf, (num_points, 3), np.float32)
        self.observation_space = gym.spaces.Dict(spaces)

    def _observe(self, state, info):
        out = {"success": np.array([bool(info.get("success", False))], dtype=np.bool_)}
        if self.obs_type == "state":
            out["observation"] = np.asarray(state, dtype=np.float32)
        else:
            out["agent_pos"] = self.env.unwrapped.data.qpos[:self.n_hand].astype(np.float32)
        if self.obs_type == "pixels":
            out["pixels"] = np.ascontiguousarray(self._render(depth=False).transpose(2, 0, 1))
        elif self.obs_type == "point_cloud":
            out["point_cloud"] = self.point_cloud()
        return out

    def reset(self, **kwargs):
        state, info = self.env.reset(**kwargs)
        return self._observe(state, {}), info


def make_adroit_gym(task: str, obs: str = "state", seed: int = 0, terminate_on_success: bool = False,
                    **kwargs) -> gym.Env:
    import warnings

    if task not in ADROIT_TASKS:
        raise ValueError(f"unknown Adroit task {task!r}; known: {', '.join(ADROIT_TASKS)}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
        env = gym.make(ADROIT_TASKS[task], max_episode_steps=None, disable_env_checker=True)
    env = AdroitObservations(env, obs=obs, **kwargs)
    if terminate_on_success:
        env = _TerminateOnSuccess(env)
    env.reset(seed=seed)
    return env


class _TerminateOnSuccess(gym.Wrapper):
    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated or bool(obs["success"][0]), truncated, info
