"""Demonstration data: collection with experts, datasets on disk, and CDP's training windows.

A dataset is a folder: ``buffer/`` (a ``TensorDictReplayBuffer`` over
``LazyMemmapStorage``, written with ``dumps``) and ``meta.json`` (how it was
made). It is written into a temporary folder beside its destination and
renamed into place when complete, so an interrupted write never leaves a
folder that loads as a dataset.

Frames are stored one observation frame each (the env's stacked frames are
unstacked on write); :class:`WindowSampler` rebuilds the ``T_o`` frames, the
history and the targets of a training window by index arithmetic, with the
episode's start masked and its end padded as DESIGN section 1 says.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer
from torchrl.envs.transforms import Transform

__all__ = ["DropActorState", "state_free_replay_buffer", "DemoDataset", "WindowSampler", "collect_demos",
           "fit_normalizer", "DatasetError"]

META = "meta.json"
BUFFER = "buffer"
FORMAT = "cdp.DemoDataset/1"


class DatasetError(ValueError):
    """A dataset folder that is missing, incomplete or does not fit."""


class DropActorState(Transform):
    """A replay-buffer transform that drops the ``"cdp"`` actor state when data is written.

    A collector stores the actor's state (history, K/V cache, queue) in
    every frame; a demonstration buffer needs none of it, and the cache alone
    is hundreds of kB a frame at the default size. To keep the state, build
    the buffer without this transform (``state_free_replay_buffer(...,
    keep_state=True)``).
    """

    def __init__(self):
        super().__init__(in_keys=[], out_keys=[])

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.exclude("cdp", ("next", "cdp"))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict


def state_free_replay_buffer(storage, keep_state: bool = False, **kwargs) -> TensorDictReplayBuffer:
    """A ``TensorDictReplayBuffer`` that drops the ``"cdp"`` state on ``extend`` (unless ``keep_state``)."""
    if not keep_state:
        kwargs["transform"] = DropActorState()
    return TensorDictReplayBuffer(storage=storage, **kwargs)


def _versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in ("cdp", "torch", "tensordict", "torchrl", "gymnasium", "mujoco", "metaworld", "numpy"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            pass
    return out


def _key_to_json(key):
    return list(key) if isinstance(key, tuple) else key


def _key_from_json(key):
    return tuple(key) if isinstance(key, list) else key


class DemoDataset:
    """Demonstration frames in memory, with their metadata; saved and loaded atomically.

    ``frames`` is a flat ``TensorDict [N]`` with the observation keys (one
    frame each), ``"action"``, ``"episode"`` (an index), ``"step"`` (the step
    within the episode) and ``"success"``; episodes are contiguous.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> frames = TensorDict(observation=torch.randn(6, 3), action=torch.randn(6, 2),
        ...                     episode=torch.tensor([0, 0, 0, 1, 1, 1]), step=torch.tensor([0, 1, 2, 0, 1, 2]),
        ...                     success=torch.ones(6, 1, dtype=torch.bool), batch_size=[6])
        >>> ds = DemoDataset(frames, {"obs_keys": ["observation"]})
        >>> ds.n_episodes, len(ds)
        (2, 6)
    """

    def __init__(self, frames: TensorDictBase, meta: dict):
        for key in ("action", "episode", "step"):
            if key not in frames.keys():
                raise DatasetError(f"dataset frames need an {key!r} entry (have {list(frames.keys())})")
        self.frames = frames
        self.meta = dict(meta)

    def __len__(self) -> int:
        return self.frames.batch_size[0]

    @property
    def n_episodes(self) -> int:
        return int(self.frames["episode"].unique().numel())

    @property
    def obs_keys(self) -> list:
        return [_key_from_json(k) for k in self.meta.get("obs_keys", [])]

    @property
    def action_dim(self) -> int:
        return int(self.frames["action"].shape[-1])

    def save(self, path) -> Path:
        """Write ``path/`` atomically: a temporary folder beside it, renamed when complete."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
        try:
            buffer = TensorDictReplayBuffer(storage=LazyMemmapStorage(len(self), scratch_dir=tmp / "scratch"))
            buffer.extend(self.frames)
            buffer.dumps(tmp / BUFFER)
            shutil.rmtree(tmp / "scratch", ignore_errors=True)
            meta = {**self.meta, "format": FORMAT, "frames": len(self), "episodes": self.n_episodes}
            with open(tmp / META, "w") as f:
                json.dump(meta, f, indent=2, default=str)
                f.flush()
                os.fsync(f.fileno())
            if path.exists():
                old = path.with_name(f".{path.name}.old-{os.getpid()}")
                os.replace(path, old)
                os.replace(tmp, path)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(tmp, path)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        self.meta = meta
        return path

    @classmethod
    def load(cls, path) -> "DemoDataset":
        """Load a dataset folder written by :meth:`save` (into memory)."""
        path = Path(path)
        if not path.is_dir():
            raise DatasetError(f"{path}: no such dataset folder (make one with `cdp collect --out {path}`)")
        meta_file = path / META
        if not meta_file.is_file():
            raise DatasetError(f"{path}: not a complete dataset (no {META}; an interrupted write?)")
        try:
            meta = json.loads(meta_file.read_text())
        except json.JSONDecodeError as err:
            raise DatasetError(f"{meta_file}: unreadable ({err})") from None
        if meta.get("format") != FORMAT:
            raise DatasetError(f"{path}: not a cdp dataset (format {meta.get('format')!r}, expected {FORMAT!r})")
        missing = [k for k in ("frames", "obs_keys", "obs_shapes", "action_dim") if k not in meta]
        if missing:
            raise DatasetError(f"{meta_file}: lacks the field(s) {missing}")
        n = int(meta["frames"])
        buffer = TensorDictReplayBuffer(storage=LazyMemmapStorage(n))
        try:
            buffer.loads(path / BUFFER)
        except Exception as err:
            raise DatasetError(f"{path / BUFFER}: cannot be loaded ({type(err).__name__}: {err})") from None
        frames = buffer[:n].exclude("index").clone()
        if len(frames) != n:
            raise DatasetError(f"{path}: {META} says {n} frames, the buffer holds {len(frames)}")
        return cls(frames, meta)


class WindowSampler:
    """Training windows of a :class:`DemoDataset`, in the layout ``CausalDiffusionPolicy.loss`` reads.

    A window at frame ``t`` of an episode holds the observation ``T_o``
    frames ending at ``t`` (the episode's first frame repeated before its
    start), the targets ``actions[t, t+M)`` (the last action repeated past
    the end), the history ``actions[t-L, t)`` with slots before the start
    masked, and each history chunk's observation: the ``T_o`` frames ending
    at the chunk's first action.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from cdp import CDPConfig
        >>> frames = TensorDict(observation=torch.arange(10.)[:, None], action=torch.arange(10.)[:, None],
        ...                     episode=torch.zeros(10, dtype=torch.long), step=torch.arange(10),
        ...                     batch_size=[10])
        >>> cfg = CDPConfig(history=4, n_valid=4, n_redundant=0, chunk=2, cyclic_period=8)
        >>> w = WindowSampler(DemoDataset(frames, {}), cfg, ["observation"]).window(torch.tensor([7]))
        >>> w["action"].squeeze(-1), w["history", "action"].squeeze(-1), w["observation"].squeeze(-1)
        (tensor([[7., 8., 9., 9.]]), tensor([[3., 4., 5., 6.]]), tensor([[6., 7.]]))
    """

    def __init__(self, dataset: DemoDataset, config, obs_keys, device="cpu"):
        self.config = config
        self.obs_keys = list(obs_keys)
        frames = dataset.frames
        missing = [k for k in self.obs_keys if k not in frames.keys(True, True)]
        if missing:
            raise DatasetError(f"the dataset has no observation {missing} (it has {list(frames.keys(True, True))})")
        self.device = torch.device(device)
        self.obs = {k: frames.get(k).to(self.device) for k in self.obs_keys}
        self.actions = frames.get("action").to(self.device).float()
        episode = frames.get("episode").reshape(-1)
        n = episode.shape[0]
        boundary = torch.ones(n, dtype=torch.bool)
        boundary[1:] = episode[1:] != episode[:-1]
        starts = boundary.nonzero().squeeze(-1)
        ends = torch.cat([starts[1:] - 1, torch.tensor([n - 1])])
        ep_of_frame = torch.cumsum(boundary.long(), 0) - 1
        self.ep_start = starts[ep_of_frame].to(self.device)
        self.ep_end = ends[ep_of_frame].to(self.device)
        self.n = n

    def __len__(self) -> int:
        return self.n

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> TensorDict:
        t = torch.randint(0, self.n, (batch_size,), generator=generator)
        return self.window(t.to(self.device))

    def _frames(self, last, start):
        """Observation keys at the T_o frames ending at ``last``: (...) -> leaves (..., T_o, ...)."""
        T = self.config.obs_frames
        idx = last[..., None] - (T - 1) + torch.arange(T, device=self.device)
        idx = torch.maximum(idx, start[..., None])
        return {k: v[idx] for k, v in self.obs.items()}

    def window(self, t: torch.Tensor) -> TensorDict:
        cfg = self.config
        L, M, c = cfg.history, cfg.horizon, cfg.chunk
        B = t.shape[0]
        start, end = self.ep_start[t], self.ep_end[t]
        target_idx = torch.minimum(t[:, None] + torch.arange(M, device=self.device), end[:, None])
        hist_idx = t[:, None] - L + torch.arange(L, device=self.device)
        mask = hist_idx >= start[:, None]
        history = torch.where(mask[..., None], self.actions[torch.maximum(hist_idx, start[:, None])], 0.0)
        chunk_first = t[:, None] - L + c * torch.arange(L // c, device=self.device)
        chunk_first = torch.maximum(chunk_first, start[:, None])
        td = TensorDict(self._frames(t, start), batch_size=[B], device=self.device)
        td.set("action", self.actions[target_idx])
        td.set("history", TensorDict({
            "action": history,
            "mask": mask,
            "obs": TensorDict(self._frames(chunk_first, start[:, None].expand_as(chunk_first)),
                              batch_size=[B, L // c], device=self.device),
        }, batch_size=[B], device=self.device))
        td.set("step", t - start)
        return td


def fit_normalizer(policy, dataset: DemoDataset) -> None:
    """Fit the policy's normaliser (actions and vector observations) to a dataset's range."""
    policy.normalizer.fit("action", dataset.frames.get("action"))
    for key in policy.state_keys:
        if key not in dataset.frames.keys(True, True):
            raise DatasetError(f"the dataset has no observation {key!r} that the policy reads")
        policy.normalizer.fit(key, dataset.frames.get(key))


def collect_demos(env_name: str, obs: str = "state", episodes: int = 10, seed: int = 0, max_steps: int = 200,
                  out=None, keep_failures: bool = False, max_attempts: int | None = None, progress: bool = True,
                  **env_kwargs) -> DemoDataset:
    """Run the env's scripted expert until ``episodes`` successful episodes are gathered.

    Uses the same TorchRL ``Collector`` that evaluates policies, one episode
    per batch. Failed episodes are dropped (as 3D Diffusion Policy does)
    unless ``keep_failures``. With ``out`` the dataset is saved there.
    """
    from torchrl.collectors import Collector
    from tqdm.auto import tqdm

    from .envs import make_env, make_expert, policy_observation_shapes

    env = make_env(env_name, obs=obs, max_steps=max_steps, seed=seed, **env_kwargs)
    obs_keys = list(policy_observation_shapes(env))
    expert = make_expert(env_name)
    max_attempts = max_attempts or 3 * episodes + 5
    collector = Collector(env, expert, frames_per_batch=max_steps, total_frames=-1, reset_at_each_iter=True,
                          auto_register_policy_transforms=False)
    kept, attempts, frames = [], 0, 0
    bar = tqdm(total=episodes, desc=f"demos {env_name} ({obs})", unit="ep", disable=not progress)
    t0 = time.time()
    try:
        for batch in collector:
            attempts += 1
            # One batch = one episode from a reset; cut at its first done.
            done = batch.get(("next", "done")).reshape(-1)
            length = int(done.nonzero()[0]) + 1 if done.any() else batch.numel()
            ep = batch[:length]
            success = bool(ep.get(("next", "success")).any())
            if success or keep_failures:
                frames_ep = TensorDict({k: v[:, -1] for k, v in ((k, ep.get(k)) for k in obs_keys)}, batch_size=[length])
                frames_ep.set("action", ep.get("action").float())
                frames_ep.set("episode", torch.full((length,), len(kept), dtype=torch.long))
                frames_ep.set("step", ep.get("step_count").reshape(-1).long())
                frames_ep.set("success", ep.get(("next", "success")).reshape(length, 1).bool())
                kept.append(frames_ep)
                frames += length
                bar.update(1)
            bar.set_postfix(expert_success=f"{sum(1 for _ in kept)}/{attempts}")
            if len(kept) >= episodes or attempts >= max_attempts:
                break
    finally:
        collector.shutdown()
        bar.close()
        env.close()
    if len(kept) < episodes:
        raise RuntimeError(f"the expert of {env_name} succeeded in {len(kept)} of {attempts} episodes; "
                           f"{episodes} were asked for")
    all_frames = torch.cat(kept) if len(kept) > 1 else kept[0]
    meta = {
        "env": env_name, "obs": obs, "expert": type(expert).__name__, "episodes_requested": episodes,
        "attempts": attempts, "expert_success_rate": len(kept) / attempts if not keep_failures else None,
        "seed": seed, "max_steps": max_steps, "env_kwargs": env_kwargs,
        "obs_keys": [_key_to_json(k) for k in obs_keys],
        "obs_shapes": {str(k): list(all_frames.get(k).shape[1:]) for k in obs_keys},
        "action_dim": int(all_frames.get("action").shape[-1]),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"), "seconds": round(time.time() - t0, 1),
        "versions": _versions(),
    }
    dataset = DemoDataset(all_frames, meta)
    if out is not None:
        dataset.save(out)
    return dataset


def dataset_size_bytes(path) -> int:
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())
