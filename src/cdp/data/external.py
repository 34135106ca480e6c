"""External demonstrations into cdp datasets.

``from_minari("D4RL/hammer/expert-v2", env="adroit/hammer")`` reads a Minari dataset with
Minari's own reader (downloaded by Minari, or ``local=True`` from the local Minari cache,
``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``) and maps it to the keys a cdp
dataset has: ``"observation"`` (a Box observation; a Dict observation gives one key per entry),
``"action"``, ``"episode"``, ``"step"`` and ``"success"`` (Minari's ``info["success"]`` where the
dataset recorded it, else the episode's termination). ``cdp import --minari ID`` does the same
from the command line and saves the result as a dataset folder.

TorchRL's ``MinariExperienceReplay`` is not used: in torchrl 0.14.1 it fills its tensordict and
then replaces it with ``memmap_like`` (an empty copy), so every entry it returns is zero
(``tests/test_external.py`` has a check that fails the day this changes, so the route can move
back to TorchRL's class).
"""
from __future__ import annotations

import torch
from tensordict import TensorDict

from .storage import DatasetError, DemoDataset
from .windows import bounds_from_ids

__all__ = ["from_minari"]


def _tree(observations, steps: int) -> dict:
    """A Minari episode's observations (a Box array, or a dict of them) without the final one."""
    if isinstance(observations, dict):
        out = {}
        for key, value in observations.items():
            for sub, leaf in _tree(value, steps).items():
                out[key if sub == "observation" else f"{key}_{sub}"] = leaf
        return out
    return {"observation": torch.as_tensor(observations)[:steps]}


def _cat_tree(parts: list) -> dict:
    return {key: torch.cat([p[key] for p in parts]) for key in parts[0]}


def from_minari(dataset_id: str, env: str | None = None, obs: str = "state", local: bool = False) -> DemoDataset:
    """A Minari dataset as a :class:`DemoDataset` (in memory; save it with ``.save(path)``).

    Args:
        dataset_id: Minari's id, e.g. ``"D4RL/hammer/expert-v2"`` (the paper's Adroit rows).
        env: the cdp env the demonstrations are for (recorded, so ``cdp train`` finds it).
        obs: the observation type they give (``"state"`` for D4RL's Adroit).
        local: read the local Minari cache instead of downloading.
    """
    import importlib.util

    if importlib.util.find_spec("minari") is None:
        raise DatasetError("reading Minari datasets needs the minari package: pip install 'cdp[minari]'")
    import minari

    try:
        dataset = minari.load_dataset(dataset_id, download=not local)
    except Exception as err:
        text = str(err).splitlines()[0][:200] if str(err) else type(err).__name__
        raise DatasetError(f"Minari dataset {dataset_id!r} could not be read ({text}); offline? use --local with "
                           "a dataset in the local Minari cache ($MINARI_DATASETS_PATH)") from None
    columns = {"observation": [], "action": [], "episode": [], "success": []}
    for e, episode in enumerate(dataset.iterate_episodes()):
        steps = len(episode.actions)
        columns["observation"].append(_tree(episode.observations, steps))
        columns["action"].append(torch.as_tensor(episode.actions).float().reshape(steps, -1))
        columns["episode"].append(torch.full((steps,), e, dtype=torch.long))
        infos = episode.infos or {}
        if "success" in infos:  # D4RL's Adroit records it; entry t+1 is the success after action t
            flag = torch.as_tensor(infos["success"]).reshape(-1).bool()
            flag = flag[1:steps + 1] if flag.numel() == steps + 1 else flag[:steps]
        else:
            flag = torch.as_tensor(episode.terminations).reshape(steps).bool()
        columns["success"].append(flag.reshape(steps, 1))
    if not columns["action"]:
        raise DatasetError(f"Minari dataset {dataset_id!r} holds no episodes")
    episode = torch.cat(columns["episode"])
    n = episode.shape[0]
    frames = TensorDict({}, batch_size=[n])
    obs_keys = []
    for key, value in _cat_tree(columns["observation"]).items():
        frames.set(key, value.float() if value.is_floating_point() else value)
        obs_keys.append(key)
    frames.set("action", torch.cat(columns["action"]))
    frames.set("episode", episode)
    frames.set("step", torch.arange(n) - bounds_from_ids(episode)[0])
    frames.set("success", torch.cat(columns["success"]))
    meta = {"env": env, "obs": obs, "source": {"minari": dataset_id}, "obs_keys": obs_keys,
            "obs_shapes": {k: list(frames.get(k).shape[1:]) for k in obs_keys},
            "action_dim": int(frames.get("action").shape[-1]), "max_steps": int(frames.get("step").max()) + 1,
            "expert": f"minari:{dataset_id}", "attempts": int(episode.max()) + 1 if n else 0}
    return DemoDataset(frames, meta)
