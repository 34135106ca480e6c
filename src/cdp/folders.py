"""Folders cdp writes (runs and datasets): one writer at a time, and a record of what cdp created.

- :class:`run_lock` holds a lock file while a run or a collection writes. It names its process
  by pid, host *and* the process's start time, so a pid the system has reused for another
  program is not taken for the owner; a lock whose process is gone is taken over; one that
  cannot be read is a one-line error naming the file and how to clear it.
- :class:`FolderRecord` keeps ``.cdp-files.json`` in a run folder: every path cdp created there.
  Overwriting, trimming and deleting touch those paths only, never a name pattern, so a user's
  file or folder beside them is never changed.
"""
from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

__all__ = ["FolderError", "run_lock", "FolderRecord", "write_json_atomic", "fsync_dir", "memory_bytes",
           "check_fits_memory"]

RECORD = ".cdp-files.json"


class FolderError(ValueError):
    """A folder cdp cannot use: not writable, in use, or holding files cdp did not write."""


def fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: Path, write) -> None:
    """``write(tmp)`` a temporary file beside ``path`` (by its name), fsync it, then rename it over ``path``: the
    old file stays until the new one is whole, and a failed write leaves nothing behind."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
        fsync_dir(path.parent)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json_atomic(path: Path, obj) -> None:
    """JSON to a temporary file beside ``path``, then renamed over it (never half written)."""
    text = json.dumps(obj, indent=2, default=str)
    write_atomic(path, lambda tmp: Path(tmp).write_text(text))


def _start_time(pid: int) -> str | None:
    """The process's start time (clock ticks since boot, /proc/PID/stat field 22), or None."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[1].split()[19]


def _alive(pid: int, started: str | None) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    now = _start_time(pid)
    return started is None or now is None or now == started


class run_lock:
    """Holds a lock file (``out/.cdp-run.lock``, or ``path``) while cdp writes to ``out``.

    One writer per folder: a second run or collection into it is refused, naming the first one's
    process. Re-entrant within one process (the CLI takes it, then ``Trainer.fit`` again).

    Example:
        >>> import tempfile
        >>> folder = tempfile.mkdtemp()
        >>> with run_lock(folder) as lock:
        ...     lock.path.name
        '.cdp-run.lock'
    """

    _held: dict = {}

    def __init__(self, out, path=None):
        self.out = Path(out)
        self.path = Path(path) if path is not None else self.out / ".cdp-run.lock"

    def _owner(self) -> dict:
        try:
            owner = json.loads(self.path.read_text())
            if not isinstance(owner, dict) or not isinstance(owner.get("pid"), int) or not 0 < owner["pid"] < 2 ** 31:
                raise ValueError("no process id")
            return owner
        except FileNotFoundError:
            return {}
        except (OSError, ValueError, UnicodeDecodeError) as err:
            raise FolderError(f"{self.path}: not a cdp lock that can be read ({err}); if no cdp run or collection "
                              f"is using {self.out}, delete {self.path}") from None

    def __enter__(self):
        key = str(self.path.resolve())
        if run_lock._held.get(key):
            run_lock._held[key] += 1
            return self
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise FolderError(f"{self.path.parent}: cannot write there ({err.strerror or err})") from None
        host, pid = os.uname().nodename, os.getpid()
        me = {"pid": pid, "host": host, "started": _start_time(pid), "since": time.strftime("%Y-%m-%dT%H:%M:%S")}
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                owner = self._owner()
                if not owner:
                    continue  # released between our two looks
                if owner.get("host") == host and not _alive(owner["pid"], owner.get("started")):
                    self.path.unlink(missing_ok=True)  # a dead run's lock: take the folder over
                    continue
                raise FolderError(
                    f"{self.out} is in use by another cdp process ({owner['pid']} on {owner.get('host')}, since "
                    f"{owner.get('since', '?')}); wait for it, or delete {self.path} if it is gone") from None
            except OSError as err:
                raise FolderError(f"{self.path.parent}: cannot write there ({err.strerror})") from None
            with os.fdopen(fd, "w") as f:
                json.dump(me, f)
            break
        else:
            raise FolderError(f"{self.path}: could not be taken (another process keeps taking it)")
        run_lock._held[key] = 1
        return self

    def __exit__(self, *exc):
        key = str(self.path.resolve())
        run_lock._held[key] -= 1
        if run_lock._held[key] == 0:
            del run_lock._held[key]
            self.path.unlink(missing_ok=True)
        return False


class FolderRecord:
    """``folder/.cdp-files.json``: the paths (relative, plain, inside the folder) cdp created there.

    ``add`` records a path *before* cdp creates it, so a write killed half-way leaves nothing
    that is not on the record; ``remove_all`` deletes the recorded paths that exist and nothing else.
    """

    def __init__(self, folder):
        self.folder = Path(folder)
        self.path = self.folder / RECORD

    def paths(self) -> list[str]:
        if not self.path.is_file():
            return []
        try:
            data = json.loads(self.path.read_text())
            paths = data["paths"]
            if not all(isinstance(p, str) for p in paths):
                raise ValueError("not a list of paths")
        except (OSError, ValueError, KeyError, TypeError, UnicodeDecodeError) as err:
            raise FolderError(f"{self.path}: cdp's record of its files cannot be read ({err}); cdp will not delete "
                              f"or overwrite anything in {self.folder} without it: move the folder's files away "
                              "or choose another --out") from None
        for p in paths:
            if Path(p).is_absolute() or ".." in Path(p).parts or not p:
                raise FolderError(f"{self.path}: names {p!r}, a path outside the folder; cdp refuses the record")
        return paths

    def add(self, *paths: str) -> None:
        have = self.paths()
        new = [p for p in paths if p not in have]
        if new:
            write_json_atomic(self.path, {"paths": have + new})

    def owns(self, relative: str) -> bool:
        return relative in self.paths()

    def existing(self) -> list[Path]:
        return [self.folder / p for p in self.paths() if os.path.lexists(self.folder / p)]

    def remove_all(self) -> None:
        import shutil

        for p in self.existing():
            if p.is_symlink() or not p.is_dir():
                p.unlink()
            else:
                shutil.rmtree(p)
        self.path.unlink(missing_ok=True)


def memory_bytes() -> int:
    """The machine's physical memory in bytes (0 where it cannot be read)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 0


def check_fits_memory(need: int, what: str, fraction: float = 0.8) -> None:
    """Refuse, before anything is allocated, work whose estimate exceeds ``fraction`` of the memory."""
    total = memory_bytes()
    if total and need > fraction * total:
        raise ValueError(f"{what} needs about {need / 2**30:.1f} GiB (an estimate), more than this machine's "
                         f"{total / 2**30:.1f} GiB of memory allows; choose smaller sizes")
