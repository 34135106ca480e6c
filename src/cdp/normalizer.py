"""Normalisation of actions and low-dimensional observations: min-max to [-1, 1], or mean / std.

Both are one affine map per key, ``x -> (x - centre) / scale``; ``modes`` records which one
each key has and where its statistics came from (the frames, or the dataset's own, such as a
LeRobot ``meta/stats.json``), and checkpoints and pretrained folders keep that record.
"""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["Normalizer", "key_name", "MODES"]

MODES = ("min-max", "mean-std")


def key_name(key) -> str:
    """A nested key as one string (``("a", "b")`` -> ``"a.b"``)."""
    return ".".join(key) if isinstance(key, tuple) else str(key)


class Normalizer(nn.Module):
    """Per-key affine maps ``x -> (x - centre) / half_range``, stored as buffers.

    Dimensions whose range (or std) is (nearly) zero are only centred, as Diffusion
    Policy's range normaliser does, so a constant input never divides by zero.

    Example:
        >>> import torch
        >>> n = Normalizer(["action"], {"action": 2})
        >>> n.fit("action", torch.tensor([[0.0, 5.0], [10.0, 5.0]]))
        >>> n.normalize("action", torch.tensor([[5.0, 5.0]]))
        tensor([[0., 0.]])
        >>> n.fit("action", torch.tensor([[0.0, 5.0], [10.0, 5.0]]), mode="mean-std")
        >>> n.normalize("action", torch.tensor([[10.0, 5.0]]))
        tensor([[1., 0.]])
        >>> n.modes["action"]
        {'mode': 'mean-std', 'from': 'data'}
    """

    def __init__(self, keys, dims: dict):
        super().__init__()
        self.keys = list(keys)
        for key in self.keys:
            name = key_name(key)
            dim = dims[key]
            self.register_buffer(f"{name.replace('.', '__')}_centre", torch.zeros(dim))
            self.register_buffer(f"{name.replace('.', '__')}_scale", torch.ones(dim))
        self.modes = {key_name(k): {"mode": "min-max", "from": "unfitted"} for k in self.keys}

    def _buffers_of(self, key):
        name = key_name(key).replace(".", "__")
        return getattr(self, f"{name}_centre"), getattr(self, f"{name}_scale")

    def set_range(self, key, low, high, eps: float = 1e-4, source: str = "data"):
        """Min-max: ``[low, high]`` onto ``[-1, 1]``."""
        centre, scale = self._buffers_of(key)
        low = torch.as_tensor(low, dtype=centre.dtype, device=centre.device).expand_as(centre)
        high = torch.as_tensor(high, dtype=centre.dtype, device=centre.device).expand_as(centre)
        half = (high - low) / 2
        centre.copy_((high + low) / 2)
        scale.copy_(torch.where(half < eps, torch.ones_like(half), half))
        self.modes[key_name(key)] = {"mode": "min-max", "from": source}

    def set_mean_std(self, key, mean, std, eps: float = 1e-4, source: str = "data"):
        """Mean / std: ``(x - mean) / std``."""
        centre, scale = self._buffers_of(key)
        mean = torch.as_tensor(mean, dtype=centre.dtype, device=centre.device).expand_as(centre)
        std = torch.as_tensor(std, dtype=centre.dtype, device=centre.device).expand_as(centre)
        centre.copy_(mean)
        scale.copy_(torch.where(std < eps, torch.ones_like(std), std))
        self.modes[key_name(key)] = {"mode": "mean-std", "from": source}

    def fit(self, key, values: torch.Tensor, mode: str = "min-max"):
        """Fit ``key`` to ``values`` (any leading dims, last = features) in ``mode``."""
        flat = values.reshape(-1, values.shape[-1]).double()
        if mode == "min-max":
            self.set_range(key, flat.min(0).values, flat.max(0).values)
        elif mode == "mean-std":
            self.set_mean_std(key, flat.mean(0), flat.std(0, unbiased=False))
        else:
            raise ValueError(f"Normalizer: mode must be one of {MODES}, got {mode!r}")

    def normalize(self, key, x):
        centre, scale = self._buffers_of(key)
        return (x - centre) / scale

    def unnormalize(self, key, x):
        centre, scale = self._buffers_of(key)
        return x * scale + centre
