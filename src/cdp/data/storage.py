"""Demonstration datasets on disk: plain binary columns and a JSON manifest, verified on load.

A dataset folder holds one raw file per key (``observation.bin``, ``action.bin``, ...) and
``meta.json``: how the data was made, and per file its dtype, shape and the byte length and
SHA-256 of every segment appended to it. Nothing in a dataset folder is ever unpickled (TorchRL's
replay-buffer ``loads`` unpickles a ``prefetch.pkl``, so it is not used), and a load only reads:
files are mapped copy-on-write, so a tensor written to in memory never reaches the disk.

- **Atomic.** A new dataset is written into a temporary folder beside its destination and
  renamed into place when complete. Appending episodes writes the new bytes at the end of each
  file, then replaces ``meta.json`` atomically: that rename is the commit, so a killed append
  leaves the dataset as it was (its stray tail bytes are cut off by the next write).
- **Verified.** Every segment's length and checksum is checked on load: a truncated, missing or
  altered file is an error that names it, never zeros.
- **Lazy.** Columns are memory-mapped, so a dataset larger than memory trains through
  :class:`~cdp.data.WindowSampler` reading only the frames its windows need.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import tempfile
import time
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

from ..folders import fsync_dir, write_json_atomic

__all__ = ["DemoDataset", "DatasetError", "FORMAT", "META"]

META = "meta.json"
FORMAT = "cdp.DemoDataset/3"        # 3: the manifest's own fields are sealed (see _seal)
_UNSEALED_FORMAT = "cdp.DemoDataset/2"  # read as it is: written before manifests were sealed
_OLD_FORMAT = "cdp.DemoDataset/1"
PARTIAL = ".cdp-partial"  # marks a temporary folder cdp made, so only cdp's are ever cleaned up
# Manifest fields that decide how the bytes are read or what the data is: sealed against edits.
_SEALED = ("frames", "episodes", "obs_keys", "obs_shapes", "action_dim", "env", "obs", "env_kwargs", "max_steps",
           "end_at_success")
_SEALED_FILE = ("key", "file", "dtype", "frame_shape", "segments")
_DTYPES = {str(d).removeprefix("torch."): d for d in (torch.float16, torch.bfloat16, torch.float32, torch.float64,
                                                       torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64,
                                                       torch.bool)}
_CHUNK = 1 << 24


class DatasetError(ValueError):
    """A dataset folder that is missing, incomplete, altered or does not fit."""


def _key_to_json(key):
    return list(key) if isinstance(key, tuple) else key


def _key_from_json(key):
    return tuple(key) if isinstance(key, list) else key


def _file_name(key) -> str:
    name = "__".join(key) if isinstance(key, tuple) else key
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name) + ".bin"


def _sha256(path: Path, offset: int, length: int) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        f.seek(offset)
        left = length
        while left:
            block = f.read(min(_CHUNK, left))
            if not block:
                break
            h.update(block)
            left -= len(block)
    return h.hexdigest()


def _write_bytes(f, tensor: torch.Tensor) -> tuple[int, str]:
    """Append ``tensor``'s bytes to the open file ``f``; returns (length, sha256)."""
    flat = tensor.detach().cpu().contiguous().reshape(-1)
    if flat.dtype == torch.bfloat16:
        flat = flat.view(torch.int16)
    h, n = hashlib.sha256(), 0
    rows = max(1, _CHUNK // max(1, flat.element_size()))
    for i in range(0, flat.numel(), rows):
        block = flat[i:i + rows].numpy().tobytes()
        f.write(block)
        h.update(block)
        n += len(block)
    return n, h.hexdigest()


def _digest(value) -> str:
    return hashlib.sha256(json.dumps(value, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _seal(meta: dict) -> dict:
    """Per-field checksums of the manifest's own content, so an edited field is named on load."""
    return {"fields": {k: _digest(meta.get(k)) for k in _SEALED},
            "files": {f["file"]: {k: _digest(f.get(k)) for k in _SEALED_FILE} for f in meta.get("files", [])}}


def _check_seal(meta_file: Path, meta: dict) -> None:
    seal = meta.get("seal")
    if not isinstance(seal, dict) or not isinstance(seal.get("fields"), dict) or not isinstance(seal.get("files"), dict):
        raise DatasetError(f"{meta_file}: its seal (the checksums of the manifest's fields) is missing or damaged")
    now = _seal(meta)
    for k in _SEALED:
        if seal["fields"].get(k) != now["fields"][k]:
            raise DatasetError(f"{meta_file}: field {k!r} was changed after cdp wrote it (it no longer matches the "
                               "manifest's seal); restore it, or collect the dataset again")
    if set(seal["files"]) != set(now["files"]):
        raise DatasetError(f"{meta_file}: its list of files was changed after cdp wrote it "
                           f"({sorted(set(seal['files']) ^ set(now['files']))})")
    for name, fields in now["files"].items():
        for k, digest in fields.items():
            if seal["files"][name].get(k) != digest:
                raise DatasetError(f"{meta_file}: field {k!r} of {name} was changed after cdp wrote it (it no longer "
                                   "matches the manifest's seal); restore it, or collect the dataset again")


def _write_meta(folder: Path, meta: dict) -> None:
    meta = {**meta, "format": FORMAT}
    meta["seal"] = _seal(meta)
    write_json_atomic(folder / META, meta)


class DemoDataset:
    """Demonstration frames, with their metadata; saved atomically, loaded verified and lazily.

    ``frames`` is a flat ``TensorDict [N]`` with the observation keys (one frame each),
    ``"action"``, ``"episode"`` (an index), ``"step"`` (the step within the episode) and
    ``"success"``; episodes are contiguous. A loaded dataset's columns are memory-mapped.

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
        check_contiguous(frames.get("episode"), frames.get("step"))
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

    def fingerprint(self) -> str:
        """A checksum of what the dataset holds (its manifest's sealed fields: files, segments' checksums,
        keys, shapes), recorded by a run so that a resume on other data is refused."""
        meta = {**self.meta}
        if "files" not in meta:
            return _digest({"frames": len(self), "columns": sorted(map(str, self.frames.keys(True, True)))})
        return _digest(_seal(meta))

    def storage(self):
        """The frames as a TorchRL ``TensorStorage`` (no copy), for a replay buffer with
        :class:`~cdp.data.WindowSampler`."""
        from torchrl.data import TensorStorage

        return TensorStorage(self.frames)

    # -- writing ---------------------------------------------------------------------------------
    def _columns(self) -> dict:
        return {k: self.frames.get(k) for k in self.frames.keys(True, True)}

    def save(self, path) -> Path:
        """Write ``path/`` atomically: a temporary folder beside it, renamed into place when complete.

        ``path`` must not exist yet, or be an empty folder, or hold a cdp dataset (replaced
        whole); a folder with other files is refused, so no user file is ever deleted.
        """
        path = Path(path)
        if len(self) == 0:
            raise DatasetError(f"{path}: a dataset needs at least one frame")
        if path.is_symlink():
            raise DatasetError(f"{path} is a symbolic link; cdp writes datasets into plain folders only")
        if path.exists():
            _check_replaceable(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        clean_partials(path)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
        (tmp / PARTIAL).touch()
        try:
            files = {}
            for key, value in self._columns().items():
                name = _file_name(key)
                if name in {f["file"] for f in files.values()}:
                    raise DatasetError(f"two keys map to the file name {name!r}")
                with open(tmp / name, "wb") as f:
                    length, digest = _write_bytes(f, value)
                    f.flush()
                    os.fsync(f.fileno())
                files[json.dumps(_key_to_json(key))] = {
                    "key": _key_to_json(key), "file": name, "dtype": str(value.dtype).removeprefix("torch."),
                    "frame_shape": list(value.shape[1:]), "segments": [{"frames": len(self), "bytes": length,
                                                                       "sha256": digest}]}
            derived = {"obs_keys": [_key_to_json(k) for k in self.obs_keys],
                       "obs_shapes": {str(k): list(self.frames.get(k).shape[1:]) for k in self.obs_keys
                                      if k in self.frames.keys(True, True)},
                       "action_dim": self.action_dim}
            meta = {**derived, **self.meta, "format": FORMAT, "frames": len(self), "episodes": self.n_episodes,
                    "files": list(files.values())}
            meta.pop("seal", None)
            _write_meta(tmp, meta)
            (tmp / PARTIAL).unlink()
            if path.exists():
                old = path.with_name(f".{path.name}.old-{os.getpid()}.tmp")
                os.replace(path, old)
                (old / PARTIAL).touch()  # a kill from here on leaves a folder the next write knows is cdp's
                os.replace(tmp, path)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(tmp, path)
            fsync_dir(path.parent)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        self.meta = meta
        return path

    @staticmethod
    def append(path, new: "DemoDataset") -> dict:
        """Append ``new``'s episodes to the dataset at ``path`` (same keys, dtypes and frame shapes).

        The new bytes go at the end of each file, then ``meta.json`` is replaced atomically; until
        that rename the dataset on disk is what it was. Returns the new metadata. Episode indices
        of ``new`` are shifted past the existing ones.
        """
        path = Path(path)
        meta = _read_meta(path)
        for f in meta["files"]:
            _column_file(path, f["file"])  # plain names of regular files inside the folder, before any write
        _cut_uncommitted(path, meta)
        files = {json.dumps(f["key"]): f for f in meta["files"]}
        columns = new._columns()
        shift = int(meta.get("episodes", 0))
        if "episode" in new.frames.keys():
            ep = new.frames.get("episode")
            _, dense = torch.unique(ep, return_inverse=True)
            columns["episode"] = (dense + shift).to(ep.dtype)
        keys = {json.dumps(_key_to_json(k)) for k in columns}
        if keys != set(files):
            raise DatasetError(f"{path}: the new episodes have keys {sorted(keys)}, the dataset {sorted(files)}")
        for key, value in columns.items():
            f = files[json.dumps(_key_to_json(key))]
            if str(value.dtype).removeprefix("torch.") != f["dtype"] or list(value.shape[1:]) != f["frame_shape"]:
                raise DatasetError(f"{path}: {f['key']!r} is {value.dtype} {list(value.shape[1:])} in the new "
                                   f"episodes, {f['dtype']} {f['frame_shape']} in the dataset")
        for key, value in columns.items():
            f = files[json.dumps(_key_to_json(key))]
            fd = os.open(path / f["file"], os.O_WRONLY | os.O_APPEND | getattr(os, "O_NOFOLLOW", 0))
            with os.fdopen(fd, "ab") as out:
                length, digest = _write_bytes(out, value)
                out.flush()
                os.fsync(out.fileno())
            f["segments"].append({"frames": len(new), "bytes": length, "sha256": digest})
        meta = {**meta, "frames": meta["frames"] + len(new), "episodes": shift + new.n_episodes,
                "files": list(files.values())}
        for field in ("attempts",):
            if field in new.meta:
                meta[field] = meta.get(field, 0) + new.meta[field]
        _write_meta(path, meta)
        return meta

    # -- reading ---------------------------------------------------------------------------------
    @classmethod
    def load(cls, path, verify: bool = True) -> "DemoDataset":
        """Load a dataset folder (memory-mapped, copy-on-write); ``verify`` checks every checksum."""
        path = Path(path)
        meta = _read_meta(path)
        n = int(meta["frames"])
        columns = {}
        for f in meta["files"]:
            file = _column_file(path, f["file"])
            need = sum(s["bytes"] for s in f["segments"])
            if sum(s["frames"] for s in f["segments"]) != n:
                raise DatasetError(f"{path / META}: {f['file']} segments do not add up to {n} frames")
            size = file.stat().st_size
            if size < need:
                raise DatasetError(f"{file}: truncated ({size} bytes, {need} expected)")
            if f["dtype"] not in _DTYPES:
                raise DatasetError(f"{path / META}: {f['file']} has an unknown dtype {f['dtype']!r}")
            dtype = _DTYPES[f["dtype"]]
            shape = (n, *f["frame_shape"])
            numel = 1
            for d in shape:
                numel *= int(d)
            if numel * torch.empty((), dtype=dtype).element_size() != need:
                raise DatasetError(f"{path / META}: {f['file']} holds {need} bytes, not {shape} of {dtype}")
            if verify:
                offset = 0
                for s in f["segments"]:
                    if _sha256(file, offset, s["bytes"]) != s["sha256"]:
                        raise DatasetError(f"{file}: altered (checksum mismatch in bytes {offset}-"
                                           f"{offset + s['bytes']})")
                    offset += s["bytes"]
            store = torch.int16 if dtype == torch.bfloat16 else dtype
            # shared=False maps the file privately: reads come from disk, writes stay in memory.
            t = torch.from_file(str(file), shared=False, size=numel, dtype=store) if numel else torch.empty(0, dtype=store)
            t = t.view(torch.bfloat16) if dtype == torch.bfloat16 else t
            columns[_key_from_json(f["key"])] = t.reshape(shape)
        frames = TensorDict({}, batch_size=[n])
        for key, value in columns.items():
            frames.set(key, value)
        missing = [k for k in map(_key_from_json, meta["obs_keys"]) if k not in frames.keys(True, True)]
        if missing:
            raise DatasetError(f"{path / META}: obs_keys names {missing[0]!r}, which the dataset has no column for "
                               f"(columns: {sorted(map(str, frames.keys(True, True)))})")
        if "episode" in frames.keys() and "step" in frames.keys():
            check_contiguous(frames.get("episode"), frames.get("step"), str(path))
            found = int(torch.unique(frames.get("episode")).numel())
            if meta.get("episodes") is not None and found != meta["episodes"]:
                raise DatasetError(f"{path / META}: says {meta['episodes']} episodes, the frames hold {found}")
        return cls(frames, meta)


def check_contiguous(episode: torch.Tensor, step: torch.Tensor, where="dataset") -> None:
    """A dataset keeps each episode's frames together, in step order (steps counting up by one):
    the windows read them so, and a file that says otherwise is refused, naming the episode."""
    episode, step = episode.reshape(-1), step.reshape(-1)
    n = episode.shape[0]
    if n == 0:
        return
    change = torch.ones(n, dtype=torch.bool)
    change[1:] = episode[1:] != episode[:-1]
    runs = episode[change]
    ids, counts = torch.unique(runs, return_counts=True)
    if (counts > 1).any():
        e = int(ids[counts > 1][0])
        at = (episode == e).nonzero().squeeze(-1)
        raise DatasetError(f"{where}: episode {e}'s frames are not contiguous (frames {int(at[0])}, ..., "
                           f"{int(at[-1])} with others between): keep each episode's frames together, in step order")
    bad = (~change[1:]) & (step[1:] != step[:-1] + 1)
    if bad.any():
        i = int(bad.nonzero()[0, 0])
        raise DatasetError(f"{where}: episode {int(episode[i])}: steps {int(step[i])}, {int(step[i + 1])} at frames "
                           f"{i}, {i + 1} are not consecutive: keep each episode's frames in step order")


def _read_meta(path: Path) -> dict:
    if not path.is_dir():
        raise DatasetError(f"{path}: no such dataset folder (make one with `cdp collect --out {path}`)")
    meta_file = path / META
    if not meta_file.is_file():
        raise DatasetError(f"{path}: not a complete dataset (no {META}; an interrupted write?)")
    try:
        meta = json.loads(meta_file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DatasetError(f"{meta_file}: unreadable ({err})") from None
    if not isinstance(meta, dict):
        raise DatasetError(f"{meta_file}: not a cdp dataset manifest")
    if meta.get("format") == _OLD_FORMAT:
        raise DatasetError(f"{path}: written by an older cdp in TorchRL's replay-buffer format, which loads by "
                           "unpickling; cdp no longer reads it: collect the demonstrations again")
    if meta.get("format") not in (FORMAT, _UNSEALED_FORMAT):
        raise DatasetError(f"{path}: not a cdp dataset (format {meta.get('format')!r}, expected {FORMAT!r})")
    missing = [k for k in ("frames", "files", "obs_keys", "obs_shapes", "action_dim") if k not in meta]
    if missing:
        raise DatasetError(f"{meta_file}: lacks the field(s) {missing}")
    _check_types(meta_file, meta)
    for f in meta["files"]:
        if Path(f["file"]).name != f["file"] or f["file"] in ("", ".", "..", META):
            raise DatasetError(f"{meta_file}: file name {f['file']!r} points outside the dataset")
    if meta["format"] == FORMAT:
        _check_seal(meta_file, meta)
    return meta


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _check_types(meta_file: Path, meta: dict) -> None:
    """Every field cdp reads has the type it needs: a one-line error naming the field, never a traceback."""
    def bad(field, want):
        raise DatasetError(f"{meta_file}: field {field!r} must be {want}, got {meta.get(field)!r}")

    if not _is_int(meta["frames"]) or meta["frames"] < 0:
        bad("frames", "a count of frames")
    if meta["frames"] == 0:
        raise DatasetError(f"{meta_file}: the dataset holds no frames")
    if meta.get("episodes") is not None and (not _is_int(meta["episodes"]) or meta["episodes"] < 1):
        bad("episodes", "a count of at least 1")
    if not _is_int(meta["action_dim"]) or meta["action_dim"] < 1:
        bad("action_dim", "a positive integer")
    if not isinstance(meta["obs_keys"], list) or not all(isinstance(k, (str, list)) for k in meta["obs_keys"]):
        bad("obs_keys", "a list of keys")
    if not isinstance(meta["obs_shapes"], dict):
        bad("obs_shapes", "a mapping of key to shape")
    if not isinstance(meta.get("env_kwargs", {}), dict):
        bad("env_kwargs", "a mapping of keyword arguments")
    if meta.get("max_steps") is not None and (not _is_int(meta["max_steps"]) or meta["max_steps"] < 1):
        bad("max_steps", "a positive integer")
    for field in ("env", "obs"):
        if meta.get(field) is not None and not isinstance(meta[field], str):
            bad(field, "a name")
    if not isinstance(meta["files"], list) or not meta["files"]:
        bad("files", "a list of column files")
    for f in meta["files"]:
        if not isinstance(f, dict) or not isinstance(f.get("file"), str) or not isinstance(f.get("dtype"), str) \
                or not isinstance(f.get("frame_shape"), list) or not all(_is_int(d) and d >= 0 for d in f["frame_shape"]) \
                or not isinstance(f.get("segments"), list) or not isinstance(f.get("key"), (str, list)):
            raise DatasetError(f"{meta_file}: a file entry is malformed ({str(f)[:120]})")
        for seg in f["segments"]:
            if not isinstance(seg, dict) or not _is_int(seg.get("frames")) or not _is_int(seg.get("bytes")) \
                    or not isinstance(seg.get("sha256"), str):
                raise DatasetError(f"{meta_file}: a segment of {f['file']} is malformed ({str(seg)[:120]})")


def _column_file(path: Path, name) -> Path:
    """A manifest's column: a plain file name inside the dataset, a regular file, never a link."""
    if not isinstance(name, str) or Path(name).name != name or name in ("", ".", "..") or name == META:
        raise DatasetError(f"{path / META}: file name {name!r} points outside the dataset")
    file = path / name
    if file.is_symlink():
        raise DatasetError(f"{file}: a symbolic link; cdp reads and writes a dataset's own files only (copy the "
                           "data into the folder)")
    if not file.is_file():
        raise DatasetError(f"{file}: missing from the dataset")
    return file


def clean_partials(path: Path) -> None:
    """Remove what a killed write of ``path`` left beside it: cdp's temporary folders (marked), only."""
    parent = path.parent
    if not parent.is_dir():
        return
    for p in parent.glob(f".{path.name}.*.tmp"):
        if p.is_dir() and not p.is_symlink() and (p / PARTIAL).is_file():
            shutil.rmtree(p, ignore_errors=True)


def _cut_uncommitted(path: Path, meta: dict) -> None:
    """Cut the tail bytes a killed append left past ``meta.json``'s segments; drop stray temp files."""
    for f in meta["files"]:
        file = _column_file(path, f["file"])
        need = sum(s["bytes"] for s in f["segments"])
        if file.stat().st_size > need:
            os.truncate(file, need)
    for stray in path.glob(f".{META}.*.tmp"):
        stray.unlink(missing_ok=True)


def _check_replaceable(path: Path) -> None:
    if not path.is_dir():
        raise DatasetError(f"{path} is a file, not a dataset folder")
    entries = [p for p in path.iterdir()]
    if not entries:
        return
    if not (path / META).is_file():
        raise DatasetError(f"{path} holds files that are not a cdp dataset ({', '.join(sorted(p.name for p in entries)[:3])}"
                           "); cdp never writes over them")
    meta = _read_meta(path)  # a damaged or foreign manifest: its own error says what is wrong
    own = {META} | {f["file"] for f in meta["files"]}
    other = [p.name for p in entries if p.name not in own and not (p.name.startswith(f".{META}.") and p.name.endswith(".tmp"))]
    if other:
        raise DatasetError(f"{path} holds files besides its dataset ({', '.join(sorted(other)[:3])}); cdp never "
                           "deletes or writes over them: move them, or choose another folder")


def dataset_size_bytes(path) -> int:
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())


def describe(meta: dict) -> str:
    return f"{meta.get('episodes')} episodes, {meta.get('frames')} frames of {meta.get('env')} ({meta.get('obs')})"


def now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S")
