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

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data.replay_buffers.samplers import Sampler

__all__ = ["WindowSampler", "EpisodeIndex", "assemble_windows", "index_episodes", "is_window_sample",
           "stored_frames", "bounds_from_ids", "gather"]

# Keys the sampler's info puts into a sample (TensorDictReplayBuffer.sample writes info into the data).
WINDOW_VALID = "_cdp_window_valid"   # [B, K] bool: the slot lies inside its episode
WINDOW_STEP = "_cdp_window_step"     # [B, K] (same value along K): the frame's step in its episode
WINDOW_STACKED = "_cdp_window_stacked"  # [B, K] (all equal): the storage stacks the T_o frames

# Where frames say which episode they belong to and where in it they sit, first match wins:
# cdp datasets, TorchRL collectors, LeRobot datasets.
TRAJ_KEYS = ("episode", ("collector", "traj_ids"), "episode_index")
STEP_KEYS = ("step", "step_count", "frame_index", "frame")  # "frame": TorchRL's LeRobot reader


def stored_frames(storage) -> TensorDictBase:
    """The frames a TorchRL storage holds, as a view (a tensor storage's own tensordict cut to its
    length, so a memmap storage is not read): columns are read from it one key at a time.
    A storage with ``ndim > 1`` gives its ``[time, env, ...]`` frames."""
    inner = getattr(storage, "_storage", None)
    if isinstance(inner, TensorDictBase):
        if getattr(storage, "ndim", 1) > 1:
            return inner if storage._is_full else inner[:storage._len_along_dim0]
        return inner[:len(storage)]
    return storage[:len(storage)]


def bounds_from_ids(ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(start, end) index, inclusive, of every frame's run of equal ids (ids laid out contiguously)."""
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


def _sort_by(primary: torch.Tensor, secondary: torch.Tensor) -> torch.Tensor:
    """The permutation that orders frames by (primary, secondary)."""
    order = torch.sort(secondary, stable=True).indices
    return order[torch.sort(primary[order], stable=True).indices]


def _write_age(storage, length: int) -> torch.Tensor:
    """How many writes ago each time coordinate (dim 0) of the storage was written, oldest first:
    a circular buffer that has wrapped starts past its last cursor."""
    age = torch.arange(length)
    cursor = getattr(storage, "_last_cursor_index", None)
    full = getattr(storage, "_is_full", False)
    if full and isinstance(cursor, int) and 0 <= cursor < length:
        age = (age - (cursor + 1)) % length
    return age


@dataclass
class EpisodeIndex:
    """Where every stored frame sits in its episode, read from what the frames say.

    Frames are put in (episode, step) order: ``order[j]`` is the flat storage index of the
    ``j``-th frame in that order and ``place`` its inverse. ``first[j]`` / ``last[j]`` bound the
    run of consecutive steps that place ``j`` belongs to: an episode, or what is left of it in a
    circular buffer that overwrote its start (the frames before a run are "before the start").
    ``step`` is each frame's step within its episode; ``shape`` the storage's own shape.
    """

    order: torch.Tensor
    place: torch.Tensor
    first: torch.Tensor
    last: torch.Tensor
    step: torch.Tensor
    shape: torch.Size
    source: str

    def __len__(self) -> int:
        return self.order.shape[0]

    def unravel(self, flat: torch.Tensor):
        """Flat frame indices as the storage takes them (a tuple of coordinates when ``ndim > 1``)."""
        if len(self.shape) == 1:
            return flat
        return tuple(torch.unravel_index(flat, tuple(self.shape)))


def _found(keys: set, candidates, given, what: str):
    if given is not None:
        if given not in keys:
            raise ValueError(f"WindowSampler: {what} key {given!r} is not in the storage (its keys: "
                           f"{sorted(map(str, keys))})")
        return given
    return next((k for k in candidates if k in keys), None)


def index_episodes(storage, traj_key=None, step_key=None, end_key=("next", "done")) -> EpisodeIndex:
    """Each stored frame's episode and step, from the frames themselves, not from storage order.

    The episode is read from a trajectory-id entry (``traj_key``, by default the first of
    ``"episode"``, ``("collector", "traj_ids")`` and ``"episode_index"`` that the storage holds)
    or, failing that, from the ``end_key`` done flags along each env's stream in write order.
    The step within the episode from ``step_key`` (default: ``"step"``, ``"step_count"`` or
    ``"frame_index"``) or, failing that, from the write order of the episode's frames. So
    flattened multi-env batches, episodes that span batches, a circular buffer that has wrapped
    and ``ndim=2`` (time x env) storages all give each frame its true episode and step. Only these
    columns are read.
    """
    data = stored_frames(storage)
    ndim = max(1, int(getattr(storage, "ndim", 1)))
    shape = data.batch_size[:ndim]
    n = shape.numel()
    if n == 0:
        raise ValueError("WindowSampler: the storage is empty")
    keys = set(data.keys(True, True))

    def column(key):
        return data.get(key).reshape(n, -1)[:, 0]

    age = _write_age(storage, shape[0]).reshape(-1, *[1] * (ndim - 1)).expand(shape).reshape(n)
    traj = _found(keys, TRAJ_KEYS, traj_key, "trajectory")
    if traj is not None:
        ids, source = column(traj).long(), f"ids {traj!r}"
    elif end_key in keys:
        # One stream per env: a new episode starts after each done, in the order the frames were written.
        stream = torch.arange(n // shape[0]).expand(shape[0], -1).reshape(n) if ndim > 1 else torch.zeros(n, dtype=torch.long)
        done = data.get(end_key).reshape(n, -1).any(-1)
        o = _sort_by(stream, age)
        before = torch.cumsum(done[o].long(), 0) - done[o].long()
        ids = torch.empty(n, dtype=torch.long)
        ids[o] = stream[o] * (n + 1) + before
        source = f"done flags {end_key!r}"
    else:
        raise KeyError(f"WindowSampler: the storage has no episode ids ({list(TRAJ_KEYS)}) nor done flags "
                       f"({end_key!r}); its keys: {sorted(map(str, keys))}")
    step = _found(keys, STEP_KEYS, step_key, "step")
    if step is not None:
        pos = column(step).long()
    else:  # steps from the write order of each episode's frames
        o = _sort_by(ids, age)
        run_start, _ = bounds_from_ids(ids[o])
        pos = torch.empty(n, dtype=torch.long)
        pos[o] = torch.arange(n) - run_start
    order = _sort_by(ids, pos)
    sid, spos = ids[order], pos[order]
    same = sid[1:] == sid[:-1]
    twice = (same & (spos[1:] == spos[:-1])).nonzero()
    if twice.numel():
        j = int(twice[0, 0])
        raise ValueError(f"WindowSampler: two frames (storage indices {int(order[j])} and {int(order[j + 1])}) say "
                         f"they are step {int(spos[j])} of episode {int(sid[j])} ({source}): trajectory ids collide, "
                         "e.g. several Collectors writing into one buffer (a MultiSyncCollector gives its workers "
                         "distinct ids), or pass traj_key= naming a unique episode id")
    boundary = torch.ones(n, dtype=torch.bool)
    boundary[1:] = ~(same & (spos[1:] == spos[:-1] + 1))
    first, last = _bounds(boundary)
    place = torch.empty(n, dtype=torch.long)
    place[order] = torch.arange(n)
    return EpisodeIndex(order, place, first, last, pos, shape, source)


def gather(storage, index, keys) -> TensorDictBase:
    """The ``[B, K]`` frames at a window sample's storage ``index`` (a tensor, or a tuple of
    coordinates for ``ndim > 1``), for ``keys`` only, read column by column with ``index_select``
    (advanced indexing with a 2-d index is several times slower on uint8 images)."""
    data = stored_frames(storage)
    if not isinstance(data, TensorDictBase):
        return storage.get(index).select(*keys)
    ndim = max(1, int(getattr(storage, "ndim", 1)))
    shape = data.batch_size[:ndim]
    if isinstance(index, tuple):
        flat = torch.zeros_like(index[0])
        for coord, size in zip(index, shape):
            flat = flat * size + coord
    else:
        flat = index
    out = TensorDict({}, batch_size=flat.shape)
    for key in keys:
        column = data.get(key)
        column = column.reshape(shape.numel(), *column.shape[ndim:])
        out.set(key, column.index_select(0, flat.reshape(-1)).reshape(*flat.shape, *column.shape[1:]))
    return out


def _revision(storage):
    """What changes whenever the storage's content does (TorchRL's own mutation counter, else its length)."""
    return (id(storage), len(storage), getattr(storage, "_mutation_revision", None))


class WindowSampler(Sampler):
    """Draws CDP training windows from a TorchRL storage of episodes.

    Episodes and steps are read from what the frames say (see :func:`index_episodes`), so any
    storage works: a :class:`~cdp.data.DemoDataset`, a buffer that one or several collectors
    fill with flattened multi-env batches, a circular buffer that has wrapped, or a storage with
    ``ndim=2`` (time x env, TorchRL's multi-env layout). A window never mixes two episodes.

    Args:
        config: the policy's :class:`~cdp.CDPConfig` (history, chunk, targets, ``T_o``).
        frames_stacked: the storage holds observations with their ``T_o`` frames already
            stacked, as a ``Collector`` over :func:`cdp.envs.make_env` writes them
            (``CatFrames`` pads the episode start the same way). ``False`` (a
            :class:`~cdp.data.DemoDataset`): one frame per step, stacked here. The policy's loss
            says which to pass when the sampled shapes show the other.
        traj_key, step_key, end_key: where episodes and steps are read (see :func:`index_episodes`).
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
                 generator: torch.Generator | None = None, step_key=None):
        self.config = config
        self.frames_stacked = frames_stacked
        self.traj_key, self.step_key, self.end_key = traj_key, step_key, end_key
        self.generator = generator
        self._index = None  # (storage revision, EpisodeIndex)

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
        """Indices ``[B, K]`` of the windows at places ``t`` of runs ``[start, end]``, and which slots
        are inside (the places are in (episode, step) order, see :class:`EpisodeIndex`)."""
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
    def episodes(self, storage) -> EpisodeIndex:
        """The storage's :class:`EpisodeIndex`, rebuilt whenever the storage's content changes."""
        revision = _revision(storage)
        if self._index is None or self._index[0] != revision:
            self._index = (revision, index_episodes(storage, self.traj_key, self.step_key, self.end_key))
        return self._index[1]

    def sample_at(self, storage, t: torch.Tensor) -> TensorDictBase:
        """The ``[B, K]`` frames (and window info) of the windows at frames ``t`` (flat storage
        indices: row-major over the storage's ``[time, env]`` shape when ``ndim > 1``)."""
        index, info = self._index_at(storage, t)
        frames = storage.get(index)
        for key, value in info.items():
            frames.set(key, value)
        return frames

    def _index_at(self, storage, t):
        ep = self.episodes(storage)
        j = ep.place[t]
        index, valid = self.window_index(j, ep.first[j], ep.last[j])
        step = ep.step[t][:, None].expand_as(index)
        stacked = torch.full_like(index, self.frames_stacked, dtype=torch.bool)
        return ep.unravel(ep.order[index]), {WINDOW_VALID: valid, WINDOW_STEP: step, WINDOW_STACKED: stacked}

    def sample(self, storage, batch_size: int):
        n = len(self.episodes(storage))
        generator = self.generator if self.generator is not None else self._rng
        t = torch.randint(0, n, (batch_size,), generator=generator)
        return self._index_at(storage, t)

    def extend(self, index) -> None:
        self._index = None

    def add(self, index) -> None:
        self._index = None

    def _empty(self):
        self._index = None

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


def assemble_windows(frames: TensorDictBase, config, obs_keys=None, obs_shapes: dict | None = None) -> TensorDict:
    """The ``[B, K]`` frames of a :class:`WindowSampler` sample in the layout the loss reads.

    ``obs_keys`` (default: the keys of ``obs_shapes``, else every key but actions, bookkeeping and
    ``"next"``) are the observations; whether the storage stacked the frames is read from the
    sample's info. ``obs_shapes`` (a policy's per-frame shapes) checks the gathered frames: a
    frame-stacked storage sampled as unstacked, or the reverse, is an error saying which to pass.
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
    if obs_keys is None and obs_shapes is not None:
        obs_keys = list(obs_shapes)
    if obs_keys is None:
        skip = {"action", "episode", "step", "success", "index", "done", "terminated", "truncated", "reward",
                "is_init", "step_count", "episode_index", "frame_index", "timestamp", "task_index",
                WINDOW_VALID, WINDOW_STEP, WINDOW_STACKED}
        obs_keys = [k for k in frames.keys(True, True)
                    if (k if isinstance(k, str) else k[0]) not in skip | {"next", "cdp", "collector", "expert_state"}]
    for key, frame in (obs_shapes or {}).items():
        _check_stacking(key, tuple(frames.get(key).shape[2:]), tuple(frame), cfg.obs_frames, stacked)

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


def _check_stacking(key, stored: tuple, frame: tuple, T: int, stacked: bool) -> None:
    want = (T, *frame) if stacked else frame
    if stored == want:
        return
    if stacked and stored == frame:
        raise ValueError(f"the storage holds one {key!r} frame per step ({list(stored)}), but the WindowSampler was "
                         f"told frames_stacked=True: use WindowSampler(config, frames_stacked=False)")
    if not stacked and stored == (T, *frame):
        raise ValueError(f"the storage holds {key!r} with its {T} frames stacked ({list(stored)}, as a Collector "
                         f"over make_env writes them), but the WindowSampler was told frames_stacked=False: use "
                         f"WindowSampler(config, frames_stacked=True)")
    raise ValueError(f"the storage's {key!r} frames have shape {list(stored)}; the policy reads {list(frame)} "
                     f"per frame ({[T, *frame]} stacked)")
