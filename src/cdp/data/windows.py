"""CDP's training windows as a TorchRL ``Sampler``, over any storage that holds episodes.

A window at frame ``t`` of an episode is what ``CausalDiffusionPolicy.loss`` reads (see
docs/design.md, "Data"): the ``T_o`` observation frames ending at ``t`` (the episode's first frame repeated
before its start), the targets ``actions[t, t+M)`` (the last action repeated past the end), the
history ``actions[t-L, t)`` with the slots before the start masked, and each history chunk's
observation, the ``T_o`` frames ending at the chunk's first action.

:class:`WindowSampler` draws ``t`` and returns, for each window, the storage indices of every
frame it needs, one row of ``K`` indices, so the buffer gathers only those frames (a memmap
dataset larger than memory trains without being loaded). The sample is a ``[B, K]`` tensordict
of frames; :func:`assemble_windows` (which ``CausalDiffusionPolicy.loss`` calls by itself) puts
them in the window layout. So::

    rb = TensorDictReplayBuffer(storage=LazyMemmapStorage(N), sampler=WindowSampler(config), batch_size=B)
    rb.extend(collected)            # e.g. from a Collector over make_env(...)
    loss = policy.loss(rb.sample())["loss"]
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data.replay_buffers.samplers import Sampler

__all__ = ["WindowSampler", "assemble_windows", "episode_bounds", "is_window_sample", "stored_frames",
           "bounds_from_ids"]

# Keys the sampler's info puts into a sample (TensorDictReplayBuffer.sample writes info into the data).
WINDOW_VALID = "_cdp_window_valid"   # [B, K] bool: the slot lies inside its episode
WINDOW_STEP = "_cdp_window_step"     # [B, K] (same value along K): t - episode start
WINDOW_STACKED = "_cdp_window_stacked"  # [B, K] (all equal): the storage stacks the T_o frames


def stored_frames(storage) -> TensorDictBase:
    """The frames a TorchRL storage holds, as a view (a tensor storage's own tensordict cut to its
    length, so a memmap storage is not read): columns are read from it one key at a time."""
    n = len(storage)
    inner = getattr(storage, "_storage", None)
    return inner[:n] if isinstance(inner, TensorDictBase) else storage[:n]


def bounds_from_ids(ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(start, end) index, inclusive, of every frame's episode, from per-frame episode ids."""
    n = ids.shape[0]
    boundary = torch.ones(n, dtype=torch.bool)
    boundary[1:] = ids[1:] != ids[:-1]
    return _bounds(boundary)


def _bounds(boundary: torch.Tensor):
    n = boundary.shape[0]
    starts = boundary.nonzero().squeeze(-1)
    ends = torch.cat([starts[1:] - 1, torch.tensor([n - 1])])
    ep = torch.cumsum(boundary.long(), 0) - 1
    return starts[ep], ends[ep]


def episode_bounds(storage, traj_key=None, end_key=("next", "done")) -> tuple[torch.Tensor, torch.Tensor]:
    """(start, end) storage index of every stored frame's episode, inclusive.

    Episodes are read as ``SliceSampler`` reads them: from a trajectory-id entry (``traj_key``,
    by default the first of ``"episode"`` and ``("collector", "traj_ids")`` that the storage has)
    or, failing that, from the ``end_key`` done flags. Only that one column is read.
    """
    n = len(storage)
    if n == 0:
        raise ValueError("WindowSampler: the storage is empty")
    data = stored_frames(storage)
    keys = set(data.keys(True, True))
    candidates = [traj_key] if traj_key is not None else ["episode", ("collector", "traj_ids")]
    key = next((k for k in candidates if k in keys), None)
    if key is not None:
        return bounds_from_ids(data.get(key).reshape(n, -1)[:, 0])
    if end_key in keys:
        done = data.get(end_key).reshape(n, -1).any(-1)
        boundary = torch.ones(n, dtype=torch.bool)
        boundary[1:] = done[:-1]
        return _bounds(boundary)
    raise KeyError(f"WindowSampler: the storage has no episode ids ({candidates}) nor done flags "
                   f"({end_key!r}); its keys: {sorted(map(str, keys))}")


class WindowSampler(Sampler):
    """Draws CDP training windows from a TorchRL storage of episodes.

    Args:
        config: the policy's :class:`~cdp.CDPConfig` (history, chunk, targets, ``T_o``).
        frames_stacked: the storage holds observations with their ``T_o`` frames already
            stacked, as a ``Collector`` over :func:`cdp.envs.make_env` writes them
            (``CatFrames`` pads the episode start the same way). ``False`` (a
            :class:`~cdp.data.DemoDataset`): one frame per step, stacked here.
        traj_key, end_key: where the episodes are read (see :func:`episode_bounds`).
        generator: the ``torch.Generator`` that draws the windows (else the buffer's, else global).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from cdp import CDPConfig
        >>> cfg = CDPConfig(history=4, n_valid=4, n_redundant=0, chunk=2, cyclic_period=8)
        >>> frames = TensorDict(observation=torch.arange(10.)[:, None], action=torch.arange(10.)[:, None],
        ...                     episode=torch.zeros(10, dtype=torch.long), batch_size=[10])
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), sampler=WindowSampler(cfg), batch_size=2)
        >>> rb.extend(frames)
        tensor([0, 1, 2, 3, 4, 5, 6, 7, 8, 9])
        >>> w = assemble_windows(WindowSampler(cfg).sample_at(rb.storage, torch.tensor([7])), cfg)
        >>> w["action"].squeeze(-1), w["history", "action"].squeeze(-1), w["observation"].squeeze(-1)
        (tensor([[7., 8., 9., 9.]]), tensor([[3., 4., 5., 6.]]), tensor([[6., 7.]]))
    """

    def __init__(self, config, frames_stacked: bool = False, traj_key=None, end_key=("next", "done"),
                 generator: torch.Generator | None = None):
        self.config = config
        self.frames_stacked = frames_stacked
        self.traj_key, self.end_key = traj_key, end_key
        self.generator = generator
        self._bounds = None  # (storage length, start, end)

    # -- layout --------------------------------------------------------------------------------
    @property
    def obs_span(self) -> int:
        """Frames gathered per observation: T_o, or 1 when the storage stacks them already."""
        return 1 if self.frames_stacked else self.config.obs_frames

    def window_length(self) -> int:
        """K, the frames one window gathers: observation, targets, history, chunk observations."""
        cfg = self.config
        return self.obs_span + cfg.horizon + cfg.history + cfg.n_chunks * self.obs_span

    def _obs_index(self, last, start):
        T = self.obs_span
        idx = last[..., None] - (T - 1) + torch.arange(T)
        return torch.maximum(idx, start[..., None])

    def window_index(self, t: torch.Tensor, start: torch.Tensor, end: torch.Tensor):
        """Storage indices ``[B, K]`` of the windows at frames ``t``, and which slots are inside."""
        cfg = self.config
        L, M, c = cfg.history, cfg.horizon, cfg.chunk
        B = t.shape[0]
        obs = self._obs_index(t, start)                                           # (B, T)
        targets = torch.minimum(t[:, None] + torch.arange(M), end[:, None])         # (B, M)
        hist = t[:, None] - L + torch.arange(L)                                    # (B, L)
        hist_valid = hist >= start[:, None]
        hist = torch.maximum(hist, start[:, None])
        first = torch.maximum(t[:, None] - L + c * torch.arange(L // c), start[:, None])   # (B, L/c)
        chunk = self._obs_index(first, start[:, None].expand_as(first)).reshape(B, -1)     # (B, L/c * T)
        index = torch.cat([obs, targets, hist, chunk], dim=1)                      # (B, K)
        valid = torch.ones_like(index, dtype=torch.bool)
        valid[:, obs.shape[1] + M: obs.shape[1] + M + L] = hist_valid
        return index, valid

    # -- Sampler -------------------------------------------------------------------------------
    def bounds(self, storage):
        n = len(storage)
        if self._bounds is None or self._bounds[0] != n:
            self._bounds = (n, *episode_bounds(storage, self.traj_key, self.end_key))
        return self._bounds[1], self._bounds[2]

    def sample_at(self, storage, t: torch.Tensor) -> TensorDictBase:
        """The ``[B, K]`` frames (and window info) of the windows at storage indices ``t``."""
        index, info = self._index_at(storage, t)
        frames = storage.get(index)
        for key, value in info.items():
            frames.set(key, value)
        return frames

    def _index_at(self, storage, t):
        start, end = self.bounds(storage)
        start, end = start[t], end[t]
        index, valid = self.window_index(t, start, end)
        step = (t - start)[:, None].expand_as(index)
        stacked = torch.full_like(index, self.frames_stacked, dtype=torch.bool)
        return index, {WINDOW_VALID: valid, WINDOW_STEP: step, WINDOW_STACKED: stacked}

    def sample(self, storage, batch_size: int):
        n = len(storage)
        generator = self.generator if self.generator is not None else self._rng
        t = torch.randint(0, n, (batch_size,), generator=generator)
        return self._index_at(storage, t)

    def _empty(self):
        self._bounds = None

    def dumps(self, path):  # nothing to keep: the windows are drawn afresh
        pass

    def loads(self, path):
        pass

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state_dict: dict) -> None:
        return None

    def __repr__(self) -> str:
        return (f"WindowSampler(history={self.config.history}, chunk={self.config.chunk}, "
                f"targets={self.config.horizon}, obs_frames={self.config.obs_frames}, "
                f"frames_stacked={self.frames_stacked})")


def is_window_sample(td: TensorDictBase) -> bool:
    return td.batch_dims == 2 and WINDOW_VALID in td.keys()


def assemble_windows(frames: TensorDictBase, config, obs_keys=None) -> TensorDict:
    """The ``[B, K]`` frames of a :class:`WindowSampler` sample in the layout the loss reads.

    ``obs_keys`` (default: every key but actions, bookkeeping and ``"next"``) are the
    observations; whether the storage stacked the frames is read from the sample's info.
    """
    cfg = config
    L, M, nc = cfg.history, cfg.horizon, cfg.n_chunks
    B, K = frames.batch_size
    stacked = bool(frames.get(WINDOW_STACKED)[0, 0])
    span = 1 if stacked else cfg.obs_frames
    if span * (1 + nc) + M + L != K:
        raise ValueError(f"a window sample of {K} frames does not fit this config (history {L}, targets {M}, "
                         f"{nc} chunks, {cfg.obs_frames} observation frames)")
    valid = frames.get(WINDOW_VALID)
    if obs_keys is None:
        skip = {"action", "episode", "step", "success", "index", "done", "terminated", "truncated", "reward",
                "is_init", "step_count", WINDOW_VALID, WINDOW_STEP, WINDOW_STACKED}
        obs_keys = [k for k in frames.keys(True, True)
                    if (k if isinstance(k, str) else k[0]) not in skip | {"next", "cdp", "collector", "expert_state"}]

    def observation(cols: slice, lead):
        out = {}
        for key in obs_keys:
            x = frames.get(key)[:, cols]                                           # (B, n*span, ...)
            x = x.reshape(B, *lead, span, *x.shape[2:])
            if stacked:  # each gathered frame holds its T_o frames already
                x = x.squeeze(len(lead) + 1)
            out[key] = x
        return out

    o, hist0 = span, span + M
    actions = frames.get("action").float()
    mask = valid[:, hist0:hist0 + L]
    td = TensorDict(observation(slice(0, o), ()), batch_size=[B], device=frames.device)
    td.set("action", actions[:, o:o + M])
    td.set("history", TensorDict({
        "action": torch.where(mask[..., None], actions[:, hist0:hist0 + L], 0.0),
        "mask": mask,
        "obs": TensorDict(observation(slice(hist0 + L, K), (nc,)), batch_size=[B, nc], device=frames.device),
    }, batch_size=[B], device=frames.device))
    td.set("step", frames.get(WINDOW_STEP)[:, 0])
    return td
