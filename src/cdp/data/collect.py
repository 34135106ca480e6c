"""Demonstrations from scripted experts through TorchRL collectors; buffers that train the policy."""
from __future__ import annotations

import time
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs.transforms import ExcludeTransform

from ..folders import run_lock
from .storage import DatasetError, DemoDataset, _check_replaceable, _key_to_json, _column_file, _read_meta, clean_partials
from .windows import WindowSampler, stored_frames

__all__ = ["DropActorState", "state_free_replay_buffer", "collect_demos", "fit_normalizer", "windows_buffer"]


class DropActorState(ExcludeTransform):
    """A replay-buffer transform that drops the ``"cdp"`` actor state when data is written.

    TorchRL's ``ExcludeTransform("cdp", ("next", "cdp"), inverse=True)``, named: a collector
    stores the actor's state (history, K/V cache, queue) in every frame; a demonstration buffer
    needs none of it, and the cache alone is hundreds of kB a frame at the default size. To keep
    the state, build the buffer without this transform (``state_free_replay_buffer(...,
    keep_state=True)``).
    """

    def __init__(self):
        super().__init__("cdp", ("next", "cdp"), inverse=True)


def state_free_replay_buffer(storage, keep_state: bool = False, **kwargs) -> TensorDictReplayBuffer:
    """A ``TensorDictReplayBuffer`` that drops the ``"cdp"`` state on ``extend`` (unless ``keep_state``)."""
    if not keep_state:
        kwargs["transform"] = DropActorState()
    return TensorDictReplayBuffer(storage=storage, **kwargs)


def windows_buffer(data, config, batch_size: int, generator: torch.Generator | None = None,
                   frames_stacked: bool | None = None) -> TensorDictReplayBuffer:
    """A replay buffer that samples training windows from a :class:`DemoDataset` or a storage.

    ``data`` is a dataset (its memory-mapped frames, no copy) or any TorchRL storage of
    episodes; ``frames_stacked`` defaults to False for a dataset and True for a storage
    (a Collector over ``make_env`` stacks the frames).
    """
    if isinstance(data, TensorDictReplayBuffer):
        data = data.storage
    if isinstance(data, DemoDataset):
        storage, stacked = data.storage(), False
    else:
        storage, stacked = data, True
    stacked = stacked if frames_stacked is None else frames_stacked
    return TensorDictReplayBuffer(storage=storage, sampler=WindowSampler(config, frames_stacked=stacked,
                                                                          generator=generator),
                                  batch_size=batch_size)


def fit_normalizer(policy, data, chunk: int = 65_536, mode: str = "min-max", stats: dict | None = None) -> None:
    """Fit the policy's normaliser (actions and vector observations) in ``mode`` (``"min-max"`` or ``"mean-std"``).

    ``data`` is a :class:`DemoDataset`, a replay buffer or a storage. A key the dataset's own
    statistics cover (``stats``, else a DemoDataset's ``meta["stats"]``, which ``cdp import
    --lerobot`` reads from LeRobot's ``meta/stats.json``) takes them, as LeRobot policies do;
    the others are computed from the frames, read in chunks, so a memory-mapped dataset is
    never loaded whole. ``policy.normalizer.modes`` records which.
    """
    from ..normalizer import MODES, key_name

    if mode not in MODES:
        raise ValueError(f"fit_normalizer: mode must be one of {MODES}, got {mode!r}")
    if isinstance(data, TensorDictReplayBuffer):
        data = data.storage
    if stats is None and isinstance(data, DemoDataset):
        stats = data.meta.get("stats")
    frames = data.frames if isinstance(data, DemoDataset) else stored_frames(data)
    n = frames.batch_size[0]
    keys = set(frames.keys(True, True))
    need = ("min", "max") if mode == "min-max" else ("mean", "std")
    for key in ["action", *policy.state_keys]:
        if key not in keys:
            raise DatasetError(f"the data has no {'observation ' if key != 'action' else ''}{key!r} that the policy "
                               f"reads (it has {sorted(map(str, keys))})")
        dim = frames.get(key).shape[-1]
        given = (stats or {}).get(key_name(key)) or {}
        if all(k in given for k in need):
            a, b = (torch.as_tensor(given[k], dtype=torch.float64).reshape(-1) for k in need)
            if a.numel() != dim or b.numel() != dim:
                raise DatasetError(f"the dataset's statistics for {key_name(key)!r} have {a.numel()} values, its "
                                   f"frames {dim} dims")
            (policy.normalizer.set_range if mode == "min-max" else policy.normalizer.set_mean_std)(
                key, a, b, source="dataset statistics")
            continue
        low = high = None
        total, sq, count = torch.zeros(dim, dtype=torch.float64), torch.zeros(dim, dtype=torch.float64), 0
        for start in range(0, n, chunk):
            x = frames.get(key)[start:min(n, start + chunk)]
            x = x.reshape(-1, x.shape[-1]).double()
            lo, hi = x.min(0).values, x.max(0).values
            low = lo if low is None else torch.minimum(low, lo)
            high = hi if high is None else torch.maximum(high, hi)
            total, sq, count = total + x.sum(0), sq + (x * x).sum(0), count + x.shape[0]
        if mode == "min-max":
            policy.normalizer.set_range(key, low, high)
        else:
            mean = total / count
            policy.normalizer.set_mean_std(key, mean, (sq / count - mean * mean).clamp_min(0).sqrt())


def _versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in ("cdp", "torch", "tensordict", "torchrl", "gymnasium", "mujoco", "metaworld", "mani-skill",
                 "sapien", "numpy"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            pass
    return out


def collect_demos(env_name: str, obs: str = "state", episodes: int = 10, seed: int = 0, max_steps: int = 200,
                  out=None, keep_failures: bool = False, max_attempts: int | None = None, progress: bool = True,
                  end_at_success: bool = False, **env_kwargs) -> DemoDataset:
    """Run the env's scripted expert until the dataset holds ``episodes`` successful episodes.

    Uses the same TorchRL ``Collector`` that evaluates policies, one episode per batch. Failed
    episodes are dropped (as 3D Diffusion Policy does) unless ``keep_failures``. Episodes run to
    ``max_steps`` (MetaWorld's demonstrations go on past success) or, with ``end_at_success``,
    end at their first success (as Push-T's human demonstrations do).

    With ``out``, every kept episode is appended to the dataset there as soon as it ends, so an
    interrupted collection keeps its finished episodes, and calling this again with the same
    ``out`` (same env, observation type and options) continues it up to ``episodes``; its env
    is seeded past the attempts already made, so no layout repeats. ``out`` must be new, an
    empty folder or such a dataset: any other folder is refused, never written over.
    """
    if episodes < 1:
        raise ValueError(f"collect_demos: episodes must be at least 1, got {episodes}")
    args = dict(env_name=env_name, obs=obs, episodes=episodes, seed=seed, max_steps=max_steps,
                keep_failures=keep_failures, max_attempts=max_attempts, progress=progress,
                end_at_success=end_at_success, **env_kwargs)
    if out is None:
        return _collect(out=None, **args)
    out = Path(out)
    # One collection per dataset at a time; the lock lies beside the folder, which a first save replaces.
    with run_lock(out, path=out.parent / f".{out.name}.cdp-lock"):
        clean_partials(out)
        ds = _collect(out=out, **args)
    return ds


def distinct_start_states(ds: DemoDataset) -> int:
    """How many episodes begin from distinct observations (every observation key's first frame, bytewise)."""
    import hashlib

    frames = ds.frames
    ep = frames.get("episode")
    first = torch.ones(ep.shape[0], dtype=torch.bool)
    first[1:] = ep[1:] != ep[:-1]
    starts = first.nonzero().squeeze(-1)
    seen = set()
    for i in starts.tolist():
        h = hashlib.sha256()
        for key in ds.obs_keys:
            h.update(frames.get(key)[i].contiguous().view(-1).view(torch.uint8).numpy().tobytes())
        seen.add(h.hexdigest())
    return len(seen)


def _collect(env_name, obs, episodes, seed, max_steps, out, keep_failures, max_attempts, progress,
             end_at_success, **env_kwargs) -> DemoDataset:
    from torchrl.collectors import Collector
    from tqdm.auto import tqdm

    from ..envs import make_env, make_expert, policy_observation_shapes

    have, prior_attempts = 0, 0
    if out is not None and out.exists():
        _check_replaceable(out)  # a file, or a folder of someone else's files: refused
        if any(out.iterdir()):
            meta = _read_meta(out)
            made = {"env": env_name, "obs": obs, "env_kwargs": env_kwargs, "max_steps": max_steps,
                    "end_at_success": end_at_success}
            for field, value in made.items():
                if json_norm(meta.get(field)) != json_norm(value):
                    raise DatasetError(f"{out} holds demonstrations with {field}={meta.get(field)!r}; this "
                                       f"collection has {field}={value!r}: use another --out")
            for f in meta["files"]:  # links or paths outside the folder: refused before anything is written
                _column_file(out, f["file"])
            have, prior_attempts = int(meta["episodes"]), int(meta.get("attempts", 0))
            if have >= episodes:
                return DemoDataset.load(out)
    env = make_env(env_name, obs=obs, max_steps=max_steps, seed=seed + prior_attempts,
                   terminate_on_success=end_at_success, **env_kwargs)
    obs_keys = list(policy_observation_shapes(env))
    expert = make_expert(env_name)
    need = episodes - have
    max_attempts = max_attempts or 3 * need + 5
    collector = Collector(env, expert, frames_per_batch=max_steps, total_frames=-1, reset_at_each_iter=True,
                          auto_register_policy_transforms=False)
    kept, attempts, stored_attempts = [], 0, 0
    bar = tqdm(total=episodes, initial=have, desc=f"demos {env_name} ({obs})", unit="ep", disable=not progress)
    t0 = time.time()

    def meta_of(frames) -> dict:
        return {
            "env": env_name, "obs": obs, "expert": type(expert).__name__, "seed": seed, "max_steps": max_steps,
            "env_kwargs": env_kwargs, "keep_failures": keep_failures, "end_at_success": end_at_success,
            "obs_keys": [_key_to_json(k) for k in obs_keys],
            "obs_shapes": {str(k): list(frames.get(k).shape[1:]) for k in obs_keys},
            "action_dim": int(frames.get("action").shape[-1]),
            "created": time.strftime("%Y-%m-%dT%H:%M:%S"), "versions": _versions(),
        }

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
                frames_ep.set("episode", torch.full((length,), have + len(kept), dtype=torch.long))
                frames_ep.set("step", ep.get("step_count").reshape(-1).long())
                frames_ep.set("success", ep.get(("next", "success")).reshape(length, 1).bool())
                kept.append(frames_ep)
                if out is not None:
                    part = DemoDataset(frames_ep, {**meta_of(frames_ep), "attempts": attempts - stored_attempts})
                    if have + len(kept) == 1:
                        part.save(out)
                    else:
                        DemoDataset.append(out, part)
                    stored_attempts = attempts
                bar.update(1)
            bar.set_postfix(expert_success=f"{len(kept)}/{attempts}")
            if len(kept) >= need or attempts >= max_attempts:
                break
    finally:
        collector.shutdown()
        bar.close()
        env.close()
    if len(kept) < need:
        raise RuntimeError(f"the expert of {env_name} succeeded in {len(kept)} of {attempts} episodes; "
                           f"{need} were asked for" + (f" (the {have + len(kept)} kept are in {out})"
                                                       if out and have + len(kept) else " (nothing was written)"))
    rate = None if keep_failures else len(kept) / attempts
    if out is None:
        frames = torch.cat(kept) if len(kept) > 1 else kept[0]
        meta = {**meta_of(frames), "attempts": attempts, "expert_success_rate": rate,
                "episodes_requested": episodes, "seconds": round(time.time() - t0, 1)}
        ds = DemoDataset(frames, meta)
        ds.meta["distinct_start_states"] = distinct_start_states(ds)
        return ds
    from .storage import _write_meta

    meta = _read_meta(out)
    meta.update({"episodes_requested": episodes, "seconds": round(meta.get("seconds", 0) + time.time() - t0, 1),
                 "expert_success_rate": None if keep_failures else meta["episodes"] / max(1, meta["attempts"]),
                 "distinct_start_states": distinct_start_states(DemoDataset.load(out, verify=False))})
    _write_meta(out, meta)
    return DemoDataset.load(out)


def json_norm(value):
    """A value as JSON gives it back (tuples as lists), for comparing with a manifest."""
    import json

    return json.loads(json.dumps(value, default=str))


