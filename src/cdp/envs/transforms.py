"""Env transforms: frame stacking for the policy's T_o observation frames."""
from __future__ import annotations

from torchrl.envs.transforms import CatFrames, Compose, UnsqueezeTransform

__all__ = ["FrameStack"]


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
