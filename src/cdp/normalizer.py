"""Min-max normalisation of actions and low-dimensional observations to [-1, 1]."""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["Normalizer", "key_name"]


def key_name(key) -> str:
    """A nested key as one string (``("a", "b")`` -> ``"a.b"``)."""
    return ".".join(key) if isinstance(key, tuple) else str(key)


class Normalizer(nn.Module):
    """Per-key affine maps ``x -> (x - centre) / half_range``, stored as buffers.

    Dimensions whose range is (nearly) zero are only centred, as Diffusion
    Policy's range normaliser does, so a constant input never divides by zero.

    Example:
        >>> import torch
        >>> n = Normalizer(["action"], {"action": 2})
        >>> n.fit("action", torch.tensor([[0.0, 5.0], [10.0, 5.0]]))
        >>> n.normalize("action", torch.tensor([[5.0, 5.0]]))
        tensor([[0., 0.]])
    """

    def __init__(self, keys, dims: dict):
        super().__init__()
        self.keys = list(keys)
        for key in self.keys:
            name = key_name(key)
            dim = dims[key]
            self.register_buffer(f"{name.replace('.', '__')}_centre", torch.zeros(dim))
            self.register_buffer(f"{name.replace('.', '__')}_scale", torch.ones(dim))

    def _buffers_of(self, key):
        name = key_name(key).replace(".", "__")
        return getattr(self, f"{name}_centre"), getattr(self, f"{name}_scale")

    def set_range(self, key, low, high, eps: float = 1e-4):
        centre, scale = self._buffers_of(key)
        low = torch.as_tensor(low, dtype=centre.dtype, device=centre.device).expand_as(centre)
        high = torch.as_tensor(high, dtype=centre.dtype, device=centre.device).expand_as(centre)
        half = (high - low) / 2
        centre.copy_((high + low) / 2)
        scale.copy_(torch.where(half < eps, torch.ones_like(half), half))

    def fit(self, key, values: torch.Tensor):
        """Fit the range of ``key`` to ``values`` (any leading dims, last = features)."""
        flat = values.reshape(-1, values.shape[-1]).float()
        self.set_range(key, flat.min(0).values, flat.max(0).values)

    def normalize(self, key, x):
        centre, scale = self._buffers_of(key)
        return (x - centre) / scale

    def unnormalize(self, key, x):
        centre, scale = self._buffers_of(key)
        return x * scale + centre
