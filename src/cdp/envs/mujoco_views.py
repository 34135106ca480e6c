"""Headless views of a MuJoCo scene for the envs built on it (MetaWorld, Adroit): RGB images,
metric depth and world-frame point clouds from one named camera."""
from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

__all__ = ["MujocoViews", "unproject_depth", "farthest_point_sample"]


def unproject_depth(depth: np.ndarray, fovy_deg: float, cam_pos: np.ndarray, cam_mat: np.ndarray) -> np.ndarray:
    """World-frame points of a MuJoCo depth image (rows top-down, as ``mujoco.Renderer`` returns them).

    A MuJoCo camera looks down its -z axis with +y up; ``depth`` is the
    distance along that axis.
    """
    H, W = depth.shape
    f = 0.5 * H / np.tan(np.deg2rad(fovy_deg) / 2)
    u = np.arange(W) + 0.5 - W / 2
    v = np.arange(H) + 0.5 - H / 2
    uu, vv = np.meshgrid(u, v)
    cam = np.stack([uu * depth / f, -vv * depth / f, -depth], axis=-1).reshape(-1, 3)
    return cam @ cam_mat.reshape(3, 3).T + cam_pos


def farthest_point_sample(points: torch.Tensor, n: int) -> torch.Tensor:
    """``n`` points by farthest-point sampling, starting from the first (deterministic).

    With fewer than ``n`` points the cloud is padded by repeating its points.
    """
    N = points.shape[0]
    if N == 0:
        return points.new_zeros(n, points.shape[1])
    if N <= n:
        return points[torch.arange(n) % N]
    import fpsample  # a maintained C++ FPS: the same points as the plain loop, ~6x faster on a CPU

    chosen = fpsample.fps_sampling(points.detach().cpu().float().contiguous().numpy(), n, start_idx=0)
    return points[torch.from_numpy(chosen.astype(np.int64)).to(points.device)]


class MujocoViews(gym.Wrapper):
    """A wrapper that renders ``camera`` of the wrapped MuJoCo env: subclasses build observations.

    Shadows and reflections are off: about 4x the frames per second of the defaults on a CPU.
    """

    def __init__(self, env, camera: str, image_size: int, depth_size: int, workspace, num_points: int):
        super().__init__(env)
        self.camera, self.image_size, self.depth_size = camera, image_size, depth_size
        self.workspace = np.asarray(workspace, dtype=np.float64)
        self.num_points = num_points
        self._renderers = {}

    def render_frame(self) -> np.ndarray:
        """A (H, W, 3) uint8 frame from the camera (for evaluation videos, whatever the policy observes)."""
        return np.ascontiguousarray(self.upright(self._render(depth=False)))

    def upright(self, image: np.ndarray) -> np.ndarray:
        return image

    def _render(self, depth: bool) -> np.ndarray:
        import mujoco

        base = self.env.unwrapped
        size = self.depth_size if depth else self.image_size
        if depth not in self._renderers:
            self._renderers[depth] = mujoco.Renderer(base.model, size, size)
            if depth:
                self._renderers[depth].enable_depth_rendering()
        r = self._renderers[depth]
        r.update_scene(base.data, camera=self.camera)
        r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        return r.render()

    def point_cloud(self) -> np.ndarray:
        """The camera's depth in the world frame, cut to ``workspace``, farthest-point sampled."""
        base = self.env.unwrapped
        cam = base.model.camera(self.camera).id
        pts = unproject_depth(self._render(depth=True), base.model.cam_fovy[cam], base.data.cam_xpos[cam],
                              base.data.cam_xmat[cam])
        low, high = self.workspace
        pts = pts[np.all((pts >= low) & (pts <= high), axis=1)]
        return farthest_point_sample(torch.from_numpy(pts).float(), self.num_points).numpy()

    def _observe(self, state, info) -> dict:
        raise NotImplementedError

    def step(self, action):
        state, reward, terminated, truncated, info = self.env.step(action)
        return self._observe(state, info), reward, terminated, truncated, info

    def close(self):
        for r in self._renderers.values():
            r.close()
        self._renderers = {}
        return super().close()
