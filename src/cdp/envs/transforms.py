"""Env transforms: frame stacking for the policy's T_o frames, and the degradations of the robustness study."""
from __future__ import annotations

import torch
from torchrl.data import Unbounded
from torchrl.envs.transforms import CatFrames, Compose, Transform, UnsqueezeTransform

__all__ = ["FrameStack", "GaussianNoise", "SubsamplePoints", "LowerResolution"]


def FrameStack(shapes: dict, n_frames: int) -> Compose:
    """Give each observation key a leading frame dim of the last ``n_frames`` frames.

    ``shapes`` maps each key to its per-frame shape; the first frames of an
    episode repeat the reset observation, as Diffusion Policy pads them.

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), FrameStack({"observation": (3,)}, 2))
        >>> env.reset()["observation"].shape
        torch.Size([2, 3])
    """
    transforms = []
    for key, shape in shapes.items():
        dim = -len(shape) - 1
        transforms.append(UnsqueezeTransform(dim=dim, in_keys=[key], out_keys=[key]))
        transforms.append(CatFrames(N=n_frames, dim=dim, in_keys=[key], out_keys=[key], padding="same"))
    return Compose(*transforms)


class _ObservationDegradation(Transform):
    """A transform on one observation key, at reset and at every step; other keys are left alone."""

    def __init__(self, key, seed: int | None = None):
        super().__init__(in_keys=[key], out_keys=[key])
        self.key = key
        self.generator = torch.Generator()
        if seed is not None:
            self.generator.manual_seed(seed)

    def _reset(self, tensordict, tensordict_reset):
        return self._call(tensordict_reset)

    def forward(self, tensordict):
        return self._call(tensordict)


class GaussianNoise(_ObservationDegradation):
    """Adds N(0, std^2) to one observation (point cloud, state, or image in [0, 1] units for uint8).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> t = GaussianNoise("point_cloud", std=0.01, seed=0)
        >>> td = t(TensorDict(point_cloud=torch.zeros(64, 3), agent_pos=torch.zeros(4)))
        >>> 0.005 < td["point_cloud"].std().item() < 0.015, bool((td["agent_pos"] == 0).all())
        (True, True)
    """

    def __init__(self, key, std: float, seed: int | None = None):
        super().__init__(key, seed)
        self.std = float(std)

    def _apply_transform(self, obs):
        noise = torch.randn(obs.shape, generator=self.generator).to(obs.device)
        if obs.dtype == torch.uint8:
            return (obs.float() + 255.0 * self.std * noise).round().clamp(0, 255).to(torch.uint8)
        return obs + self.std * noise.to(obs.dtype)


class SubsamplePoints(_ObservationDegradation):
    """Keeps a random ``n`` of a point cloud's points (the paper's 64 and 128-point settings)."""

    def __init__(self, key, n: int, seed: int | None = None):
        super().__init__(key, seed)
        self.n = int(n)

    def _apply_transform(self, obs):
        N = obs.shape[-2]
        if self.n > N:
            raise ValueError(f"SubsamplePoints({self.key!r}): asked for {self.n} points of a {N}-point cloud")
        idx = torch.randperm(N, generator=self.generator)[: self.n].to(obs.device)
        return obs.index_select(-2, idx)

    def transform_observation_spec(self, observation_spec):
        spec = observation_spec[self.key]
        shape = list(spec.shape)
        shape[-2] = self.n
        observation_spec[self.key] = Unbounded(shape=shape, dtype=spec.dtype, device=spec.device)
        return observation_spec


class LowerResolution(_ObservationDegradation):
    """Renders an image at ``size`` x ``size`` and scales it back up: less detail, same shape."""

    def __init__(self, key, size: int):
        super().__init__(key)
        self.size = int(size)

    def _apply_transform(self, obs):
        import torch.nn.functional as F

        lead, (C, H, W) = obs.shape[:-3], obs.shape[-3:]
        x = obs.reshape(-1, C, H, W).float()
        x = F.interpolate(F.interpolate(x, size=(self.size, self.size), mode="area"), size=(H, W), mode="nearest")
        if obs.dtype == torch.uint8:
            x = x.round().clamp(0, 255).to(torch.uint8)
        return x.reshape(*lead, C, H, W).to(obs.dtype)
