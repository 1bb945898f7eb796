"""Atomic file output: a file is either complete or absent, never half-written.

Every writer of results, checkpoints, storages' records and logs goes through
:func:`atomic_write` (a temporary file in the same folder, fsync, ``os.replace``). A write that
runs out of room (a full disk, a quota, a file-size limit) raises :class:`DiskFullError`, which
names the file and says that its previous version is still there.

Example:
    >>> import json, os, tempfile
    >>> from dell_rl.data.atomic import write_json_atomic
    >>> path = os.path.join(tempfile.mkdtemp(), "sub", "result.json")
    >>> write_json_atomic(path, {"summary": {"success_rate": 100.0}})
    >>> json.load(open(path))["summary"]["success_rate"]
    100.0
"""

from __future__ import annotations

import errno
import json
import math
import os
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

try:
    import fcntl
except ImportError:  # not POSIX: directory_lock does not lock
    fcntl = None

__all__ = ["DirectoryBusyError", "DiskFullError", "atomic_write", "directory_lock", "non_finite",
           "write_json_atomic"]

_NO_ROOM = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}


class DiskFullError(OSError):
    """No room to write a file (``ENOSPC``, ``EDQUOT`` or ``EFBIG``); the target is unchanged."""


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], object], mode: int = 0o644) -> Path:
    """Call ``write(f)`` on a temporary binary file next to ``path``, then rename it to ``path``.

    Parent folders are created. On any error the target is left as it was and the temporary
    file is removed; running out of room raises :class:`DiskFullError`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException as err:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(err, OSError) and err.errno in _NO_ROOM and not isinstance(err, DiskFullError):
            kept = "its previous version is unchanged" if path.exists() else "nothing was written"
            raise DiskFullError(err.errno, f"no room to write {path} ({os.strerror(err.errno)}); "
                                f"{kept}: free disk space (or raise the quota / file-size limit) "
                                "and run the command again") from err
        raise
    return path


def non_finite(obj, where: str = "") -> str | None:
    """The path (``"stages/0/driving_score"``) of the first NaN / inf number inside nested
    dicts and lists, or None: JSON has no spelling for them and a reader would choke or lie.

    Example:
        >>> non_finite({"sr": [50.0, float("nan")]}), non_finite([1.0])
        ('sr/1', None)
    """
    if isinstance(obj, float) and not math.isfinite(obj):
        return where or "the value"
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, (list, tuple)) else ()
    for key, value in items:
        found = non_finite(value, f"{where}/{key}" if where else str(key))
        if found:
            return found
    return None


def write_json_atomic(path: str | os.PathLike, obj, indent: int = 2) -> None:
    """Write ``obj`` as indented JSON to ``path`` atomically; NaN / inf are refused."""
    bad = non_finite(obj)
    if bad:
        raise ValueError(f"refusing to write a non-finite number (at {bad}) to JSON file {path}")
    text = json.dumps(obj, indent=indent, allow_nan=False) + "\n"
    atomic_write(path, lambda f: f.write(text.encode()))


class DirectoryBusyError(RuntimeError):
    """Another process holds the :func:`directory_lock` of a directory."""


@contextmanager
def directory_lock(path: str | os.PathLike) -> Iterator[Path]:
    """Hold an exclusive lock on the output directory ``path`` while the block runs.

    The lock is ``flock`` on ``.<name>.lock`` beside the directory (so that clearing the
    directory cannot drop it); the operating system releases it when the process ends, however
    it ends, so a killed run leaves no stale lock. A second process asking for it raises
    :class:`DirectoryBusyError` at once: two runs sharing one ``--out`` would clear and overwrite
    each other's files. Without ``fcntl`` (not POSIX) nothing is locked.

    Example:
        >>> import tempfile
        >>> out = Path(tempfile.mkdtemp()) / "run"
        >>> with directory_lock(out):
        ...     try:
        ...         with directory_lock(out):
        ...             pass
        ...     except DirectoryBusyError as err:
        ...         print("busy")
        busy
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if fcntl is None:
        yield path
        return
    fd = os.open(path.parent / f".{path.name}.lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise DirectoryBusyError(
                f"another process is writing {path}; wait for it to finish or choose another "
                "output directory (--out)"
            ) from None
        yield path
    finally:
        os.close(fd)
