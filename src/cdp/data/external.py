"""External demonstrations into cdp datasets: Minari, LeRobot, Diffusion Policy's zarr, robomimic's HDF5.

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

import json
from pathlib import Path

import torch
from tensordict import TensorDict

from .storage import DatasetError, DemoDataset
from .windows import bounds_from_ids

__all__ = ["from_minari", "from_lerobot", "from_zarr", "from_hdf5", "check_against_env", "lerobot_key", "as_key"]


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


# -- one builder for every format ---------------------------------------------------------------------
def _as_frames(x) -> torch.Tensor:
    """An array as a tensor of frames; an image stored [H, W, 3] (or 1) becomes [3, H, W], and one whose
    values are all integers in 0..255 is stored as uint8 (the values themselves are kept exactly)."""
    import numpy as np

    t = torch.from_numpy(np.ascontiguousarray(x))
    if t.dim() == 4 and t.shape[-1] in (1, 3) and t.shape[1] not in (1, 3):   # (N, H, W, C) -> (N, C, H, W)
        t = t.permute(0, 3, 1, 2).contiguous()
        if t.is_floating_point() and bool(((t >= 0) & (t <= 255) & (t == t.round())).all()):
            t = t.to(torch.uint8)
    if t.dtype == torch.float16:
        t = t.float()
    return t


def _build(columns: dict, actions: torch.Tensor, lengths: list, success: torch.Tensor | None, where: str,
           meta: dict) -> DemoDataset:
    """Frames of contiguous episodes (``lengths`` in order) as a dataset, every value checked finite."""
    n = int(sum(lengths))
    episode = torch.repeat_interleave(torch.arange(len(lengths)), torch.tensor(lengths, dtype=torch.long))
    if actions.shape[0] != n:
        raise DatasetError(f"{where}: 'action' has {actions.shape[0]} frames, the episodes {n}")
    if any(k <= 0 for k in lengths):
        raise DatasetError(f"{where}: episode {next(i for i, k in enumerate(lengths) if k <= 0)} has no frames")
    if actions.dim() != 2 or actions.shape[-1] == 0:
        raise DatasetError(f"{where}: 'action' frames must be vectors of at least one number, got shape "
                           f"{list(actions.shape[1:])}")
    if not (actions.is_floating_point() or actions.dtype in (torch.int8, torch.int16, torch.int32, torch.int64)):
        raise DatasetError(f"{where}: 'action' holds {actions.dtype} values, not numbers")
    for key, value in list(columns.items()):
        if value.dtype == torch.bool:  # a contact switch or the like: its values as 0.0 / 1.0
            columns[key] = value = value.float()
        if value[0].numel() == 0:
            raise DatasetError(f"{where}: observation {key!r} has empty frames (shape {list(value.shape[1:])})")
    for key, value in {"action": actions, **columns}.items():
        if value.shape[0] != n:
            raise DatasetError(f"{where}: {key!r} has {value.shape[0]} frames, the episodes {n}")
        if value.dtype == torch.float64 and bool((value.abs() > torch.finfo(torch.float32).max).any()):
            i = int((value.abs() > torch.finfo(torch.float32).max).reshape(n, -1).any(-1).nonzero()[0, 0])
            raise DatasetError(f"{where}: {key!r} holds values beyond float32's range in episode {int(episode[i])} "
                               f"(frame {i}); cdp trains in float32")
        if value.is_floating_point():
            bad = ~torch.isfinite(value.reshape(n, -1)).all(-1)
            if bad.any():
                i = int(bad.nonzero()[0, 0])
                raise DatasetError(f"{where}: {key!r} holds NaN or inf in episode {int(episode[i])} (frame {i}); "
                                   "cdp imports finite values only")
    if not columns:
        raise DatasetError(f"{where}: no observation to import besides the actions")
    frames = TensorDict({}, batch_size=[n])
    for key, value in columns.items():
        frames.set(key, value)
    frames.set("action", actions.float() if actions.dtype != torch.float64 else actions)
    frames.set("episode", episode)
    starts = torch.cumsum(torch.tensor([0, *lengths[:-1]]), 0)
    frames.set("step", torch.arange(n) - starts[episode])
    frames.set("success", (torch.zeros(n, 1, dtype=torch.bool) if success is None
                           else success.reshape(n, 1).bool()))
    obs_keys = list(columns)
    meta = {"obs": "state", **meta, "obs_keys": [_json_key(k) for k in obs_keys],
            "obs_shapes": {str(k): list(frames.get(k).shape[1:]) for k in obs_keys},
            "action_dim": int(frames.get("action").shape[-1]), "max_steps": int(max(lengths)),
            "attempts": len(lengths), "episodes_requested": len(lengths)}
    return DemoDataset(frames, meta)


def _pick(available: dict, obs_keys, where: str) -> dict:
    if obs_keys is None:
        return available
    missing = [k for k in obs_keys if k not in available]
    if missing:
        raise DatasetError(f"{where}: no observation {missing[0]!r} (it has {sorted(available)})")
    return {k: available[k] for k in obs_keys}


def _check_size(where: str, arrays) -> None:
    """The arrays' declared shapes fit in memory (a damaged header can declare petabytes): checked before
    reading, as collect and train check theirs."""
    import math

    from ..folders import check_fits_memory

    need = sum(math.prod(a.shape) * a.dtype.itemsize for a in arrays)
    try:
        check_fits_memory(need, f"importing {where} (its arrays declare {need / 1e9:.1f} GB)")
    except ValueError as err:
        raise DatasetError(str(err)) from None


def _renamed(columns: dict, key_map: dict | None, where: str) -> dict:
    """Arrays renamed by ``key_map`` (``{"state": "observation"}``; a dotted target nests), as ``--map`` does for
    every importer; an unknown source, or a target that would lose data or leak the actions, is refused."""
    if not key_map:
        return columns
    unknown = [k for k in key_map if k not in columns]
    if unknown:
        raise DatasetError(f"{where}: --map {unknown[0]}: no such array (it has {sorted(columns)})")
    names = {k: as_key(key_map[k]) if k in key_map else k for k in columns}
    _check_targets(names, where)
    return {names[k]: v for k, v in columns.items()}


def check_against_env(ds: DemoDataset, env_name: str, obs: str, env_kwargs=None) -> None:
    """An imported dataset fits ``env_name``'s observations and actions (checked at import time)."""
    from ..envs import make_env, policy_observation_shapes

    env = make_env(env_name, obs=obs, **(env_kwargs or {}))
    try:
        shapes = {k: tuple(s[1:]) for k, s in policy_observation_shapes(env).items()}
        action_dim = int(env.action_spec.shape[-1])
    finally:
        env.close()
    if ds.action_dim != action_dim:
        raise DatasetError(f"the dataset's actions have {ds.action_dim} dims; {env_name} acts in {action_dim}")
    columns = {tuple(json.loads(k)) if k.startswith("[") else json.loads(k): c
               for k, c in ds.meta.get("source_columns", {}).items()}
    for key in ds.obs_keys:
        if key not in shapes:
            have = tuple(ds.frames.get(key).shape[1:])
            fits = [k for k, s in shapes.items() if s == have and k not in ds.obs_keys]
            hint = (f"--map {columns.get(key, '.'.join(key) if isinstance(key, tuple) else key)}="
                    f"{'.'.join(fits[0]) if isinstance(fits[0], tuple) else fits[0]}" if len(fits) == 1 else "--map")
            raise DatasetError(f"the dataset's observation {key!r} is not one {env_name} ({obs}) gives (it gives "
                               f"{sorted(map(str, shapes))}; rename with {hint})")
        have = tuple(ds.frames.get(key).shape[1:])
        if have != shapes[key]:
            raise DatasetError(f"the dataset's {key!r} frames are {list(have)}; {env_name} ({obs}) gives "
                               f"{list(shapes[key])}")


# -- LeRobot ------------------------------------------------------------------------------------------
# LeRobot's columns keep LeRobot's names, nested as TorchRL's LeRobotExperienceReplay nests them, so a policy
# trained on an import reads the buffer route's data and back: observation.state -> ("observation", "state"),
# observation.images.<cam> -> ("observation", "image", <cam>), any other dotted name split at its dots.
_LEROBOT_BOOKKEEPING = {"episode_index", "frame_index", "timestamp", "index", "task_index", "next.reward",
                        "next.done", "next.success", "task"}
_IMAGES = "observation.images."
RESERVED_KEYS = ("action", "episode", "step", "success", "task_index")


def as_key(name):
    """A key as the command line writes it (``observation.state``) as a tensordict key (``("observation", "state")``)."""
    if isinstance(name, (tuple, list)):
        return tuple(name) if len(name) > 1 else name[0]
    return tuple(name.split(".")) if "." in name else name


def lerobot_key(column: str, key_map: dict | None = None):
    """The key LeRobot column ``column`` gets, the one TorchRL's ``LeRobotExperienceReplay`` gives it."""
    if key_map and column in key_map:
        return as_key(key_map[column])
    if column.startswith(_IMAGES):
        return ("observation", "image", column[len(_IMAGES):])
    return as_key(column)


def _check_targets(names: dict, where: str) -> None:
    """Two columns onto one key, or a column onto the actions or the bookkeeping, would lose data or leak the
    target into the input: refused, naming both."""
    seen = {}
    for column, key in names.items():
        if key == "" or (isinstance(key, tuple) and "" in key):
            raise DatasetError(f"{where}: --map gives {column!r} an empty name; give KEY (a dotted KEY nests)")
        if key in RESERVED_KEYS or (isinstance(key, tuple) and key[0] in RESERVED_KEYS):
            raise DatasetError(f"{where}: --map puts {column!r} onto {key!r}, a key cdp keeps for "
                               f"{'the actions' if key == 'action' else 'its own bookkeeping'}; choose another name")
        if key in seen:
            raise DatasetError(f"{where}: --map puts {seen[key]!r} and {column!r} onto one key {key!r}; one would "
                               "be lost")
        seen[key] = column


def _lerobot_folder(source: str, revision: str | None = None) -> Path:
    """A local LeRobot folder, or the hub id's snapshot (what TorchRL's LeRobotExperienceReplay reads)."""
    path = Path(source).expanduser()
    if path.exists():
        if not (path / "meta" / "info.json").is_file():
            raise DatasetError(f"{path}: not a LeRobot dataset (no meta/info.json; a LeRobot folder holds "
                               "meta/info.json, data/chunk-*/*.parquet and meta/episodes)")
        return path
    if "/" not in source or source.count("/") > 1 or source.startswith((".", "/", "~")):
        raise DatasetError(f"{source}: no such folder, and not a hub id (owner/name)")
    try:
        from huggingface_hub import snapshot_download

        return Path(snapshot_download(source, repo_type="dataset", revision=revision))
    except ImportError:
        raise DatasetError("downloading a LeRobot dataset needs huggingface_hub: pip install 'cdp[import]'") from None
    except Exception as err:
        text = str(err).splitlines()[0][:200] if str(err) else type(err).__name__
        raise DatasetError(f"LeRobot dataset {source!r} could not be downloaded ({text}); offline? download it "
                           "once to a folder and pass the folder") from None


def _parquet_columns(files: list) -> dict:
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    tables = []
    for f in files:
        try:
            tables.append(pq.read_table(f))
        except (pa.ArrowException, OSError) as err:
            raise DatasetError(f"{f}: not a readable parquet file ({' '.join(str(err).split())[:120]})") from None
    for f, t in zip(files[1:], tables[1:]):
        if t.schema != tables[0].schema:
            diff = sorted(set(map(str, t.schema)) ^ set(map(str, tables[0].schema)))
            raise DatasetError(f"{f}: its columns differ from {files[0].name}'s ({'; '.join(diff)[:160]})")
    table = pa.concat_tables(tables)
    if table.num_rows == 0:
        raise DatasetError(f"{files[0].parent.parent}: the data files hold no rows")
    out = {}
    for name in table.column_names:
        col = table.column(name).combine_chunks()
        if col.null_count:
            row = int(np.flatnonzero(np.asarray(col.is_null()))[0])
            raise DatasetError(f"{files[0].parent.parent}: column {name!r} is empty (null) in row {row}; cdp imports "
                               "complete frames only")
        if pa.types.is_struct(col.type):      # an image feature: {"bytes": png/jpeg, "path": ...}
            out[name] = ("images", col.field("bytes").to_pylist())
            continue
        if pa.types.is_string(col.type) or pa.types.is_large_string(col.type):
            continue
        values = col.to_numpy(zero_copy_only=False)
        if values.dtype == object:            # list<...> columns: one array per frame
            rows = [np.asarray(v) for v in values]
            shapes = {r.shape for r in rows}
            if len(shapes) > 1:
                first = rows[0].shape
                i = next(i for i, r in enumerate(rows) if r.shape != first)
                raise DatasetError(f"{files[0].parent.parent}: column {name!r} has frames of different shapes (row 0 "
                                   f"{list(first)}, row {i} {list(rows[i].shape)})")
            values = np.stack(rows)
        if values.dtype == object or values.dtype.kind in "USO":
            raise DatasetError(f"{files[0].parent.parent}: column {name!r} holds {values.dtype} values, not numbers")
        out[name] = values
    return out


def _decode_images(blobs: list, where: str = "images"):
    import io

    import numpy as np
    from PIL import Image

    frames = []
    for i, b in enumerate(blobs):
        try:
            frames.append(np.asarray(Image.open(io.BytesIO(b)).convert("RGB")))
        except Exception as err:  # PIL raises several classes for a damaged or unknown image
            raise DatasetError(f"{where}: row {i} is not a decodable image ({type(err).__name__})") from None
    if len({f.shape for f in frames}) > 1:
        raise DatasetError(f"{where}: images of different sizes ({frames[0].shape} and "
                           f"{next(f.shape for f in frames if f.shape != frames[0].shape)})")
    return np.stack(frames)


def _decode_video(folder: Path, info: dict, key: str, episodes: list, data: dict, v3: bool):
    """The frames of video column ``key`` (uint8 [N, H, W, 3]) in the parquet rows' order, by PyAV."""
    import numpy as np

    try:
        import av
    except ImportError:
        raise DatasetError(f"{folder}: column {key!r} is a video; decoding it needs PyAV: pip install 'cdp[import]' "
                           "(or --obs-keys without it)") from None
    fps = float(info["fps"])
    shape = info["features"][key].get("shape", [])
    ep_of_row, ts = data["episode_index"].astype(np.int64), data["timestamp"].astype(np.float64)
    rows = {int(r["episode_index"]): r for r in episodes}
    out = None
    by_file: dict = {}
    for i, (e, t) in enumerate(zip(ep_of_row.tolist(), ts.tolist())):
        r = rows.get(e)
        if r is None:
            raise DatasetError(f"{folder}: episode {e} has frames but no row in the episode metadata")
        if v3:
            file = folder / info["video_path"].format(video_key=key, chunk_index=int(r[f"videos/{key}/chunk_index"]),
                                                      file_index=int(r[f"videos/{key}/file_index"]))
            t = t + float(r[f"videos/{key}/from_timestamp"])
        else:
            chunk = e // int(info.get("chunks_size", 1000))
            file = folder / info["video_path"].format(episode_chunk=chunk, video_key=key, episode_index=e)
        by_file.setdefault(file, []).append((i, int(round(t * fps))))
    for file, wanted in by_file.items():
        if not file.is_file():
            raise DatasetError(f"{file}: the video of {key!r} is missing from the dataset")
        with av.open(str(file)) as container:
            decoded = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
        for i, k in wanted:
            if k >= len(decoded):
                raise DatasetError(f"{file}: frame {k} asked for, the video holds {len(decoded)}")
            if out is None:
                out = np.empty((len(ep_of_row), *decoded[k].shape), dtype=np.uint8)
            out[i] = decoded[k]
    if out is None:
        out = np.zeros((0, *shape), dtype=np.uint8)
    return out


def _lerobot_tasks(folder: Path) -> dict:
    """LeRobot's task table (``meta/tasks.parquet`` in v3, ``meta/tasks.jsonl`` in v2.x): index -> text."""
    if (folder / "meta" / "tasks.parquet").is_file():
        import pyarrow.parquet as pq

        table = pq.read_table(folder / "meta" / "tasks.parquet").to_pylist()
        # v3 writes the task text as the (pandas) index column "__index_level_0__" or as "task".
        return {int(r["task_index"]): str(r.get("task", r.get("__index_level_0__", ""))) for r in table}
    if (folder / "meta" / "tasks.jsonl").is_file():
        rows = [json.loads(line) for line in (folder / "meta" / "tasks.jsonl").read_text().splitlines() if line.strip()]
        return {int(r["task_index"]): str(r["task"]) for r in rows}
    return {}


def _lerobot_stats(folder: Path, names: dict) -> dict:
    """LeRobot's ``meta/stats.json`` for the imported columns, keyed as the normaliser names keys (``"a.b"``):
    ``{"observation.state": {"mean": [...], "std": [...], "min": [...], "max": [...]}}``."""
    import math

    from ..normalizer import key_name

    path = folder / "meta" / "stats.json"
    if not path.is_file():
        return {}
    try:
        stats = json.loads(path.read_text())
    except ValueError as err:
        raise DatasetError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(stats, dict):
        raise DatasetError(f"{path}: holds a {type(stats).__name__}, not a table of columns")
    out = {}
    for column, key in names.items():
        entry = stats.get(column)
        if not isinstance(entry, dict):
            continue
        kept = {}
        for field in ("min", "max", "mean", "std"):
            if field not in entry:
                continue
            values = entry[field]
            flat = values if isinstance(values, list) else [values]
            while flat and isinstance(flat[0], list):   # image stats are [C, 1, 1]
                flat = [v for row in flat for v in row]
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in flat):
                raise DatasetError(f"{path}: {column!r} {field} holds a value that is not a finite number")
            kept[field] = [float(v) for v in flat]
        if kept:
            out[key_name(key)] = kept
    return out


def from_lerobot(source: str, env: str | None = None, obs: str | None = None, key_map: dict | None = None,
                 obs_keys=None, revision: str | None = None) -> DemoDataset:
    """A LeRobot dataset (format v2.x or v3.x) as a :class:`DemoDataset`.

    ``source`` is a local folder in LeRobot's on-disk layout (``meta/info.json``,
    ``data/chunk-*/*.parquet``, ``meta/episodes/*.parquet`` in v3 or ``meta/episodes.jsonl`` in
    v2.x) or a hub id (``"lerobot/pusht"``), downloaded by ``huggingface_hub`` as TorchRL's
    ``LeRobotExperienceReplay`` does; the ``lerobot`` package is not needed. Columns keep
    LeRobot's names, nested as ``LeRobotExperienceReplay`` nests them: ``observation.state``
    is ``("observation", "state")``, ``observation.images.<camera>`` is ``("observation",
    "image", <camera>)`` (decoded from PNG or, for video columns, by PyAV, to ``uint8 [3, H, W]``),
    ``observation.environment_state`` is ``("observation", "environment_state")``; ``next.success``
    is ``"success"``, and the task of each frame is kept as ``"task_index"`` with its text in
    ``meta["tasks"]``. LeRobot's ``meta/stats.json`` is kept as ``meta["stats"]``, which training
    normalises with (``fit_normalizer``). ``key_map`` renames (``{"observation.state": "agent_pos"}``: the names an
    env gives); ``obs_keys`` chooses, in either spelling (``"observation.state"``).
    """
    import numpy as np

    folder = _lerobot_folder(source, revision)
    info_path = folder / "meta" / "info.json"
    try:
        info = json.loads(info_path.read_text())
    except (ValueError, UnicodeDecodeError) as err:
        raise DatasetError(f"{info_path}: not valid JSON ({' '.join(str(err).split())[:120]})") from None
    if not isinstance(info, dict) or not isinstance(info.get("features", {}), dict):
        raise DatasetError(f"{info_path}: must be a JSON object with a 'features' table, got "
                           f"{type(info).__name__ if not isinstance(info, dict) else 'features ' + repr(info['features'])[:60]}")
    version = str(info.get("codebase_version", "")).lstrip("v")
    if not version.split(".")[0].isdigit() or int(version.split(".")[0]) not in (2, 3):
        raise DatasetError(f"{folder / 'meta' / 'info.json'}: LeRobot format {info.get('codebase_version')!r}; "
                           "cdp reads v2.x and v3.x")
    v3 = int(version.split(".")[0]) >= 3
    files = sorted((folder / "data").rglob("*.parquet")) if (folder / "data").is_dir() else []
    if not files:
        raise DatasetError(f"{folder}: no data/chunk-*/*.parquet files")
    data = _parquet_columns(files)
    for need in ("action", "episode_index"):
        if need not in data:
            raise DatasetError(f"{folder}: the data has no {need!r} column (it has {sorted(data)})")
    order = np.lexsort((data["frame_index"] if "frame_index" in data else np.arange(len(data["episode_index"])),
                        data["episode_index"]))
    data = {k: ("images", [v[1][i] for i in order]) if isinstance(v, tuple) else v[order] for k, v in data.items()}
    features = info.get("features", {})
    video_keys = [k for k, f in features.items() if f.get("dtype") == "video"]
    episodes = []
    if video_keys:
        if v3:
            import pyarrow.parquet as pq

            for f in sorted((folder / "meta" / "episodes").rglob("*.parquet")):
                episodes.extend(pq.read_table(f).to_pylist())
        elif (folder / "meta" / "episodes.jsonl").is_file():
            episodes = [json.loads(line) for line in (folder / "meta" / "episodes.jsonl").read_text().splitlines()
                        if line.strip()]
        if not episodes:
            raise DatasetError(f"{folder}: video columns {video_keys} but no episode metadata "
                               f"({'meta/episodes/*.parquet' if v3 else 'meta/episodes.jsonl'})")
    all_columns = list(dict.fromkeys([*data, *video_keys]))
    unknown = [k for k in (key_map or {}) if k not in all_columns]
    if unknown:
        raise DatasetError(f"{folder}: --map names {unknown[0]!r}, not a column (columns: {sorted(all_columns)})")
    wanted = [c for c in all_columns if c in (key_map or {}) or c != "action" and c.startswith("observation.")
              and c not in _LEROBOT_BOOKKEEPING]
    names = {c: lerobot_key(c, key_map) for c in wanted}
    _check_targets(names, str(folder))
    chosen = None if obs_keys is None else [as_key(k) for k in obs_keys]
    columns = {}
    for name, key in names.items():
        if chosen is not None and key not in chosen:
            continue
        if name in video_keys:
            value = _decode_video(folder, info, name, episodes, data, v3)
        elif isinstance(data[name], tuple):
            value = _decode_images(data[name][1], f"{folder}: column {name!r}")
        else:
            value = data[name]
        columns[key] = _as_frames(value)
    columns = _pick(columns, chosen, str(folder))
    ep = data["episode_index"].astype(np.int64)
    ids, lengths = np.unique(ep, return_counts=True)
    if "frame_index" in data:
        _check_frame_indices(folder, ep, data["frame_index"].astype(np.int64), ids, lengths)
    success = torch.from_numpy(data["next.success"].astype(bool)) if "next.success" in data else None
    meta = {"env": env, "source": {"lerobot": str(source), "format": f"v{version}"}, "expert": f"lerobot:{source}",
            "fps": info.get("fps"), "source_columns": {json.dumps(_json_key(k)): c for c, k in names.items()}}
    stats = _lerobot_stats(folder, {**{c: k for c, k in names.items() if k in columns}, "action": "action"})
    if stats:
        meta["stats"] = stats
    if "task_index" in data:
        tasks = _lerobot_tasks(folder)
        columns_extra = {"task_index": torch.from_numpy(data["task_index"].astype(np.int64))}
        meta["tasks"] = {str(i): tasks.get(i, "") for i in sorted(set(data["task_index"].astype(int).tolist()))}
    else:
        columns_extra = {}
    kind = obs or ("pixels" if any(f.get("dtype") in ("video", "image") for c, f in features.items()
                                    if c in names and names[c] in columns) else "state")
    meta["obs"] = kind
    ds = _build(columns, _as_frames(data["action"]).reshape(len(ep), -1), lengths.tolist(), success, str(folder),
                meta)
    for key, value in columns_extra.items():
        ds.frames.set(key, value)
    return ds


def _check_frame_indices(folder: Path, ep, frame, ids, lengths) -> None:
    """Each episode's frames, sorted, must be its frame_index 0, 1, ..., n - 1: a repeated index means two
    episodes share one episode_index (they would be merged, interleaved), a gap a missing frame."""
    import numpy as np

    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    expected = np.arange(len(ep)) - np.repeat(starts, lengths)
    wrong = np.flatnonzero(frame != expected)
    if wrong.size:
        i = int(wrong[0])
        e = int(ep[i])
        seen = frame[ep == e]
        dup = np.flatnonzero(np.bincount(seen - seen.min()) > 1) + seen.min() if seen.size else []
        why = (f"holds frame_index {int(dup[0])} more than once: two episodes share episode_index {e}; give each "
               "its own index") if len(dup) else (f"has frame_index {sorted(set(seen.tolist()))[:4]}... where "
                                                  f"0..{len(seen) - 1} are expected (a frame is missing)")
        raise DatasetError(f"{folder}: episode_index {e} {why}")


def _json_key(key):
    return list(key) if isinstance(key, tuple) else key


# -- Diffusion Policy's zarr --------------------------------------------------------------------------
def from_zarr(path, env: str | None = None, obs: str = "state", obs_keys=None, key_map: dict | None = None) -> DemoDataset:
    """A Diffusion Policy replay buffer (``data/<key>``, ``data/action``, ``meta/episode_ends``; zarr
    format 2 as their files are, or 3) as a :class:`DemoDataset`. Every array of ``data`` but the
    action becomes an observation of the same name (or those ``obs_keys`` names), renamed by ``key_map``
    (``{"state": "observation"}``: the name an env gives)."""
    import numpy as np

    try:
        import zarr
    except ImportError:
        raise DatasetError("reading zarr stores needs zarr: pip install 'cdp[import]'") from None
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such zarr store")
    try:
        root = zarr.open_group(str(path), mode="r")
    except Exception as err:
        raise DatasetError(f"{path}: not a zarr store ({str(err).splitlines()[0][:160]})") from None
    for group, what in (("data", "data/"), ("meta", "meta/episode_ends")):
        if group not in root:
            raise DatasetError(f"{path}: no {what} (a Diffusion Policy replay buffer has data/<key>, data/action "
                               "and meta/episode_ends)")
    if "episode_ends" not in root["meta"]:
        raise DatasetError(f"{path}: no meta/episode_ends (a Diffusion Policy replay buffer has data/<key>, "
                           "data/action and meta/episode_ends)")
    if "action" not in root["data"]:
        raise DatasetError(f"{path}: no data/action")
    if not hasattr(root["meta"]["episode_ends"], "dtype"):
        raise DatasetError(f"{path}: meta/episode_ends is a group, not an array of episode ends")
    raw = np.asarray(root["meta"]["episode_ends"][:])
    if raw.dtype.kind not in "iuf" or (raw.dtype.kind == "f" and not (raw == np.round(raw)).all()):
        raise DatasetError(f"{path}: meta/episode_ends must hold whole numbers, got {raw.dtype} {raw.ravel()[:4].tolist()}")
    ends = raw.astype(np.int64)
    if ends.ndim != 1:
        raise DatasetError(f"{path}: meta/episode_ends must be 1-d, got shape {list(ends.shape)}")
    if ends.size == 0 or (np.diff(ends) <= 0).any() or ends[0] <= 0:
        raise DatasetError(f"{path}: meta/episode_ends must increase from above 0, got {ends[:5].tolist()}...")
    lengths = np.diff(np.concatenate([[0], ends])).tolist()
    n = int(ends[-1])
    arrays = {name: root["data"][name] for name in sorted(root["data"].array_keys())}
    for name, array in arrays.items():
        if array.dtype.kind not in "biuf":
            raise DatasetError(f"{path}: data/{name} holds {array.dtype} values, not numbers")
        if array.shape[0] != n:  # past the data, or frames after the last episode's end
            raise DatasetError(f"{path}: data/{name} has {array.shape[0]} frames but meta/episode_ends ends at {n}"
                               f" ({'frames that lie in no episode' if array.shape[0] > n else 'episodes past the data'})")
    available = {k: v for k, v in arrays.items() if k != "action"}
    picked = _pick(available, obs_keys, str(path))
    _check_size(str(path), [arrays["action"], *picked.values()])
    columns = {k: _as_frames(np.asarray(v[:n])) for k, v in picked.items()}
    columns = _renamed(columns, key_map, str(path))
    return _build(columns, _as_frames(np.asarray(arrays["action"][:n])).reshape(n, -1), lengths, None, str(path),
                  {"env": env, "obs": obs, "source": {"zarr": str(path)}, "expert": f"zarr:{path.name}"})


def to_zarr(dataset: DemoDataset, out, key_map: dict | None = None) -> Path:
    """Write ``dataset`` as a Diffusion Policy / DP3 replay buffer: ``data/<key>`` (one row a frame),
    ``data/action`` and ``meta/episode_ends`` (zarr format 2, as those projects write it), so that a
    dataset made here trains in Diffusion Policy, DP3 or the official CDP code. Images are written
    ``[N, H, W, C]`` uint8 (their layout); everything else as stored. ``key_map`` renames
    (``{"agent_pos": "state"}``: DP3's name for the robot state; a nested key is written dotted
    unless renamed). :func:`from_zarr` reads it back to the same arrays. Written beside ``out``
    and renamed into place, so an interrupted write leaves nothing; ``out`` must not exist.

    Example:
        >>> import tempfile, torch
        >>> from pathlib import Path
        >>> from tensordict import TensorDict
        >>> from cdp.data import DemoDataset, from_zarr, to_zarr
        >>> frames = TensorDict(agent_pos=torch.randn(5, 4), action=torch.randn(5, 2),
        ...                     episode=torch.tensor([0, 0, 0, 1, 1]), step=torch.tensor([0, 1, 2, 0, 1]),
        ...                     batch_size=[5])
        >>> ds = DemoDataset(frames, {"obs_keys": ["agent_pos"]})
        >>> path = to_zarr(ds, Path(tempfile.mkdtemp()) / "demo.zarr", key_map={"agent_pos": "state"})
        >>> back = from_zarr(path, key_map={"state": "agent_pos"})
        >>> torch.equal(back.frames["agent_pos"], frames["agent_pos"]), back.n_episodes
        (True, 2)
    """
    import os
    import shutil
    import tempfile

    import numpy as np

    try:
        import zarr
    except ImportError:
        raise DatasetError("writing zarr stores needs zarr: pip install 'cdp[import]'") from None
    out = Path(out)
    if out.is_symlink():  # dangling or not: renaming the store onto it would drop the link
        raise DatasetError(f"{out} is a symbolic link; cdp writes a zarr store only where nothing is")
    if out.exists():
        raise DatasetError(f"{out} exists; cdp writes a zarr store only where nothing is")
    key_map = dict(key_map or {})
    names = {}
    for key in dataset.obs_keys:
        spelled = ".".join(key) if isinstance(key, tuple) else key
        names[key] = key_map.pop(spelled, spelled)
    if key_map:
        raise DatasetError(f"--map {next(iter(key_map))}: not an observation of the dataset ({dataset.obs_keys})")
    clash = [n for n in names.values() if n == "action"] or [n for n in names.values()
                                                             if list(names.values()).count(n) > 1]
    if clash:
        raise DatasetError(f"{out}: two arrays would be named {clash[0]!r}; rename with --map")
    episode = dataset.frames.get("episode")
    starts = torch.nonzero(torch.cat([torch.tensor([True]), episode[1:] != episode[:-1]])).flatten()
    ends = torch.cat([starts[1:], torch.tensor([len(dataset)])]).numpy().astype(np.int64)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        root = zarr.open_group(str(tmp / "store"), mode="w", zarr_format=2)
        data = root.create_group("data")
        for key, name in names.items():
            value = dataset.frames.get(key)
            if value.dim() == 4 and value.shape[1] in (1, 3):          # [N, C, H, W] -> their [N, H, W, C]
                value = value.permute(0, 2, 3, 1)
            data.create_array(name, data=np.ascontiguousarray(value.numpy()), chunks=(min(len(value), 1000),
                                                                                     *value.shape[1:]))
        data.create_array("action", data=dataset.frames.get("action").numpy())
        root.create_group("meta").create_array("episode_ends", data=ends)
        os.replace(tmp / "store", out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


# -- robomimic's HDF5 ---------------------------------------------------------------------------------
def from_hdf5(path, env: str | None = None, obs: str = "state", obs_keys=None, key_map: dict | None = None) -> DemoDataset:
    """A robomimic HDF5 file (``data/demo_<i>/actions``, ``data/demo_<i>/obs/<key>``) as a
    :class:`DemoDataset`, demos in robomimic's order (by ``i``); success from the demos' ``dones``
    where recorded. ``key_map`` renames observations as :func:`from_zarr`'s does."""
    import numpy as np

    try:
        import h5py
    except ImportError:
        raise DatasetError("reading HDF5 files needs h5py: pip install 'cdp[import]'") from None
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such HDF5 file")
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise DatasetError(f"{path}: not an HDF5 file ({err})") from None
    with f:
        if "data" not in f:
            raise DatasetError(f"{path}: no data/ group (robomimic keeps demos in data/demo_<i>)")
        demos = [k for k in f["data"].keys() if k.startswith("demo_") and k[5:].isdigit()]
        if not demos:
            raise DatasetError(f"{path}: data/ holds no demo_<i> groups")
        demos.sort(key=lambda k: int(k[5:]))
        parts, actions, lengths, dones = {}, [], [], []
        for name in demos:
            demo = f["data"][name]
            for need in ("actions", "obs"):
                if need not in demo:
                    raise DatasetError(f"{path}: data/{name} has no {need!r}")
            _check_size(f"{path}: data/{name}", [demo["actions"], *(demo["obs"][k] for k in demo["obs"].keys()
                                                                   if hasattr(demo["obs"][k], "shape"))])
            a = np.asarray(demo["actions"])
            if a.dtype.kind not in "biuf":
                raise DatasetError(f"{path}: data/{name}/actions holds {a.dtype} values, not numbers")
            if len(a) == 0:
                raise DatasetError(f"{path}: data/{name} has 0 frames; remove it or record it again")
            if actions and a.reshape(len(a), -1).shape[1] != actions[0].shape[1]:
                raise DatasetError(f"{path}: data/{name}/actions are {a.reshape(len(a), -1).shape[1]} wide, "
                                   f"data/{demos[0]}'s {actions[0].shape[1]}")
            obs_group = {k: demo["obs"][k] for k in demo["obs"].keys()}
            chosen = _pick(obs_group, obs_keys, f"{path}: data/{name}/obs")
            for k, v in chosen.items():  # per demo: a frame too many here and one too few there must not balance out
                if not hasattr(v, "shape"):
                    raise DatasetError(f"{path}: data/{name}/obs/{k} is a group, not an array")
                if v.dtype.kind not in "biuf":
                    raise DatasetError(f"{path}: data/{name}/obs/{k} holds {v.dtype} values, not numbers")
                if parts.get(k) and v.shape[1:] != parts[k][0].shape[1:]:
                    raise DatasetError(f"{path}: data/{name}/obs/{k} frames are {list(v.shape[1:])}, data/{demos[0]}'s "
                                       f"{list(parts[k][0].shape[1:])}")
                if v.shape[0] != len(a):
                    raise DatasetError(f"{path}: data/{name}/obs/{k} has {v.shape[0]} frames, data/{name}/actions "
                                       f"{len(a)}; each observation needs one action")
            if parts and set(chosen) != set(parts):
                raise DatasetError(f"{path}: data/{name}/obs has {sorted(chosen)}, earlier demos {sorted(parts)}")
            for k, v in chosen.items():
                parts.setdefault(k, []).append(np.asarray(v))
            actions.append(a.reshape(len(a), -1))
            lengths.append(len(a))
            dones.append(np.asarray(demo["dones"]).astype(bool) if "dones" in demo else np.zeros(len(a), bool))
    columns = _renamed({k: _as_frames(np.concatenate(v)) for k, v in parts.items()}, key_map, str(path))
    return _build(columns, torch.from_numpy(np.concatenate(actions)), lengths, torch.from_numpy(np.concatenate(dones)),
                  str(path), {"env": env, "obs": obs, "source": {"hdf5": str(path)}, "expert": f"hdf5:{path.name}"})
