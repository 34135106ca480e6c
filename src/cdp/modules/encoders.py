"""Observation encoders: observation keys -> ``("cdp", "obs_tokens")``.

Every encoder reads observations with a leading frame dimension,
``[*batch, T_o, *frame_shape]``, and writes one token per frame,
``[*batch, T_o, d_model]``. Each key gets a network chosen by its frame
shape (a vector, a ``[C, H, W]`` image, an ``[N, 3]`` point cloud); the
per-key features of a frame are concatenated and projected to one token.
The three classes differ in what their first key must be, so
``PointCloudEncoder({"point_cloud": (512, 3), "agent_pos": (9,)})`` is 3D
Diffusion Policy's encoder, point cloud plus robot state.
"""
from __future__ import annotations

from typing import Mapping

import torch
from tensordict.nn import TensorDictModule
from torch import nn

__all__ = ["StateEncoder", "ImageEncoder", "PointCloudEncoder", "frame_kind"]

OBS_TOKENS = ("cdp", "obs_tokens")


def frame_kind(frame_shape) -> str:
    """``"state"``, ``"image"`` or ``"point_cloud"`` for one frame's shape."""
    frame_shape = tuple(frame_shape)
    if len(frame_shape) == 1:
        return "state"
    if len(frame_shape) == 2 and frame_shape[-1] in (3, 6):
        return "point_cloud"
    if len(frame_shape) == 3 and frame_shape[0] in (1, 3, 4):
        return "image"
    raise ValueError(
        f"cannot tell the kind of an observation frame of shape {list(frame_shape)}: expected "
        "[D] (state), [N, 3] or [N, 6] (point cloud) or [C, H, W] with C in (1, 3, 4) (image)"
    )


def check_observation(key, x, frame_shape, obs_frames):
    """Raise a ValueError naming ``key`` unless ``x`` is ``[..., obs_frames, *frame_shape]``."""
    n = len(frame_shape)
    if x.dim() < n + 1 or tuple(x.shape[-n:]) != tuple(frame_shape) or x.shape[-n - 1] != obs_frames:
        raise ValueError(
            f"observation {key!r}: expected shape [..., {obs_frames}, "
            f"{', '.join(map(str, frame_shape))}] ({obs_frames} frames of {list(frame_shape)}), "
            f"got {list(x.shape)}"
        )


class _StateNet(nn.Module):
    def __init__(self, dim: int, out: int = 128):
        super().__init__()
        self.out_features = out
        self.net = nn.Sequential(nn.Linear(dim, out), nn.Mish(), nn.Linear(out, out))

    def forward(self, x):
        return self.net(x)


class _SpatialSoftmax(nn.Module):
    """Expected (x, y) image coordinates of each channel's softmax (Diffusion Policy's keypoints)."""

    def forward(self, x):
        N, C, H, W = x.shape
        attn = x.flatten(2).softmax(-1)                                       # (N, C, H*W)
        ys = torch.linspace(-1, 1, H, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1, 1, W, device=x.device, dtype=x.dtype)
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
        grid = torch.stack([grid_x.flatten(), grid_y.flatten()], dim=-1)      # (H*W, 2)
        return (attn @ grid).flatten(1)                                       # (N, 2C)


class _ImageNet(nn.Module):
    """A small GroupNorm conv net with spatial-softmax keypoints and random-crop augmentation."""

    def __init__(self, shape, out: int = 64, crop: float = 0.9, channels=(32, 32, 64, 64)):
        super().__init__()
        C, H, W = shape
        self.crop_hw = (max(1, int(round(H * crop))), max(1, int(round(W * crop))))
        layers, c_in = [], C
        for i, c_out in enumerate(channels):
            layers += [nn.Conv2d(c_in, c_out, 3, stride=2 if i % 2 == 0 else 1, padding=1),
                       nn.GroupNorm(8, c_out), nn.Mish()]
            c_in = c_out
        self.conv = nn.Sequential(*layers)
        self.keypoints = _SpatialSoftmax()
        self.proj = nn.Linear(2 * c_in, out)
        self.out_features = out

    def forward(self, x):
        if x.dtype == torch.uint8:
            x = x.float() / 255.0
        x = x * 2 - 1
        x = self._crop(x)
        return self.proj(self.keypoints(self.conv(x)))

    def _crop(self, x):
        N, _, H, W = x.shape
        h, w = self.crop_hw
        if not self.training:
            top, left = (H - h) // 2, (W - w) // 2
            return x[:, :, top:top + h, left:left + w]
        # A random crop per image, gathered with one index op.
        top = torch.randint(0, H - h + 1, (N,), device=x.device)
        left = torch.randint(0, W - w + 1, (N,), device=x.device)
        rows = (top[:, None] + torch.arange(h, device=x.device))[:, None, :, None]  # (N, 1, h, 1)
        cols = (left[:, None] + torch.arange(w, device=x.device))[:, None, None, :]  # (N, 1, 1, w)
        n = torch.arange(N, device=x.device)[:, None, None, None]
        return x.permute(0, 2, 3, 1)[n, rows, cols].squeeze(1).permute(0, 3, 1, 2)


class _PointNet(nn.Module):
    """3D Diffusion Policy's point encoder: per-point MLP with LayerNorm, max-pool, projection."""

    def __init__(self, shape, out: int = 64):
        super().__init__()
        dims = (shape[-1], 64, 128, 256)
        layers = []
        for a, b in zip(dims[:-1], dims[1:]):
            layers += [nn.Linear(a, b), nn.LayerNorm(b), nn.ReLU()]
        self.mlp = nn.Sequential(*layers)
        self.proj = nn.Sequential(nn.Linear(256, out), nn.LayerNorm(out))
        self.out_features = out

    def forward(self, x):
        return self.proj(self.mlp(x).amax(dim=1))


_NETS = {"state": _StateNet, "image": _ImageNet, "point_cloud": _PointNet}


class _FrameTokenizer(nn.Module):
    def __init__(self, keys, shapes, d_model, obs_frames):
        super().__init__()
        self.keys, self.shapes, self.obs_frames = keys, shapes, obs_frames
        nets = []
        for shape in shapes:
            kind = frame_kind(shape)
            nets.append(_NETS[kind](shape[0]) if kind == "state" else _NETS[kind](shape))
        self.nets = nn.ModuleList(nets)
        self.proj = nn.Sequential(nn.Linear(sum(n.out_features for n in nets), d_model), nn.LayerNorm(d_model))

    def forward(self, *observations):
        feats, batch = [], None
        for key, shape, net, x in zip(self.keys, self.shapes, self.nets, observations):
            check_observation(key, x, shape, self.obs_frames)
            n = len(shape)
            lead = x.shape[:-n]                                               # (*batch, T_o)
            if batch is not None and lead != batch:
                raise ValueError(f"observation {key!r}: batch shape {list(lead)} differs from "
                                 f"{self.keys[0]!r}'s {list(batch)}")
            batch = lead
            x = x.reshape(-1, *shape)
            if x.dtype != torch.uint8:
                x = x.to(self.proj[0].weight.dtype)
            feats.append(net(x).reshape(*lead, -1))                           # (*batch, T_o, F_k)
        return self.proj(torch.cat(feats, dim=-1))                            # (*batch, T_o, D)


class _Encoder(TensorDictModule):
    kind: str = ""

    def __init__(self, shapes: Mapping, d_model: int = 256, obs_frames: int = 2):
        if not shapes:
            raise ValueError(f"{type(self).__name__}: give at least one observation key and its frame shape")
        keys = list(shapes)
        frame_shapes = [tuple(int(s) for s in shapes[k]) for k in keys]
        first = frame_kind(frame_shapes[0])
        if first != self.kind:
            raise ValueError(f"{type(self).__name__}: the first key {keys[0]!r} must be a {self.kind} "
                             f"observation, got a {first} of frame shape {list(frame_shapes[0])}")
        super().__init__(_FrameTokenizer(keys, frame_shapes, d_model, obs_frames),
                         in_keys=keys, out_keys=[OBS_TOKENS])
        self.shapes = dict(zip(keys, frame_shapes))
        self.d_model = d_model
        self.obs_frames = obs_frames

    @property
    def n_tokens(self) -> int:
        """Tokens per observation: one per frame."""
        return self.obs_frames

    def build_kwargs(self) -> dict:
        """What :meth:`CausalDiffusionPolicy.load` needs to rebuild this encoder."""
        return {"shapes": [[list(k) if isinstance(k, tuple) else k, list(s)] for k, s in self.shapes.items()],
                "d_model": self.d_model, "obs_frames": self.obs_frames}


class StateEncoder(_Encoder):
    """An MLP per low-dimensional key.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> enc = StateEncoder({"observation": (39,)}, d_model=32)
        >>> td = TensorDict({"observation": torch.randn(4, 2, 39)}, batch_size=[4])
        >>> enc(td)["cdp", "obs_tokens"].shape
        torch.Size([4, 2, 32])
    """

    kind = "state"


class ImageEncoder(_Encoder):
    """Diffusion Policy's image encoder (GroupNorm conv net, spatial softmax, random crop).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> enc = ImageEncoder({"pixels": (3, 84, 84), "agent_pos": (4,)}, d_model=32)
        >>> td = TensorDict({"pixels": torch.zeros(2, 2, 3, 84, 84, dtype=torch.uint8),
        ...                  "agent_pos": torch.zeros(2, 2, 4)}, batch_size=[2])
        >>> enc(td)["cdp", "obs_tokens"].shape
        torch.Size([2, 2, 32])
    """

    kind = "image"


class PointCloudEncoder(_Encoder):
    """3D Diffusion Policy's point-cloud encoder (and an MLP for any state keys after it).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> enc = PointCloudEncoder({"point_cloud": (128, 3), ("robot", "pos"): (4,)}, d_model=32)
        >>> td = TensorDict({"point_cloud": torch.randn(3, 2, 128, 3),
        ...                  "robot": {"pos": torch.randn(3, 2, 4)}}, batch_size=[3])
        >>> enc(td)["cdp", "obs_tokens"].shape
        torch.Size([3, 2, 32])
    """

    kind = "point_cloud"


ENCODERS = {"state": StateEncoder, "image": ImageEncoder, "point_cloud": PointCloudEncoder}
