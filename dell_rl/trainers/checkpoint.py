"""Atomic checkpoints of a lifelong run: one file, replaced whole, never half-written, read
without running code.

A checkpoint (``RUN_DIR/checkpoint.pt``) holds everything a resumed run needs to end with the
results an uninterrupted run of the same seed gives: model (with its DPMMs), optimizer and LR
schedule of the stage in progress, strategy state, torch RNG, progress (task, stage, next epoch,
counters) and the study's results so far. It is written with :func:`torch.save` into a temporary
file, then renamed over the old one (:func:`dell_rl.data.atomic.atomic_write`); a full disk
leaves the old one in place.

**Safe to open.** Run directories are shared, so reading one must not run code: a checkpoint
holds only tensors and plain values (``dict``, ``list``, ``tuple``, ``str``, numbers, ``None``)
and is read with ``torch.load(weights_only=True)`` (:mod:`dell_rl.data.safe_load`);
:func:`save_checkpoint` refuses anything else (a numpy array, an object) with the key that holds
it. A file naming other Python globals (a crafted pickle, a checkpoint of dell-rl before
checkpoint version 2, which kept numpy arrays) is refused with :class:`CheckpointError` before
any of it runs.

Example:
    >>> import tempfile, os
    >>> from dell_rl.trainers.checkpoint import load_checkpoint, save_checkpoint
    >>> path = os.path.join(tempfile.mkdtemp(), "checkpoint.pt")
    >>> save_checkpoint(path, {"progress": {"task": 1}}, config_hash="abc")
    >>> load_checkpoint(path, config_hash="abc")["progress"]
    {'task': 1}
    >>> load_checkpoint(path, config_hash="xyz")
    Traceback (most recent call last):
    ...
    dell_rl.trainers.checkpoint.CheckpointError: ... was written with another config (hash abc, this run xyz); resume with the config it was written with, or start a new run directory
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any

import torch

from dell_rl.data.atomic import atomic_write
from dell_rl.data.safe_load import UnreadableFileError, UnsafeFileError, check_plain, load_tensors

__all__ = ["CHECKPOINT_FILE", "CheckpointError", "load_checkpoint", "save_checkpoint"]

CHECKPOINT_FILE = "checkpoint.pt"
_FORMAT = "dell-rl lifelong checkpoint"
#: 2: tensors and plain values only, read with weights_only=True (1 held numpy arrays)
_VERSION = 2
_RESTART = ("start the run again in a new run directory (or delete {path} and rerun without "
            "--resume); the results.json of finished runs stay valid")


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be resumed: missing, corrupted, unsafe, old, or from another config."""


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any], config_hash: str) -> None:
    """Write ``payload`` (plus format, version and ``config_hash``) atomically to ``path``.

    Raises:
        TypeError: ``payload`` holds something other than tensors and plain values (the message
            names its key); nothing is written.
        dell_rl.data.atomic.DiskFullError: the disk filled up; the previous checkpoint is kept.
    """
    ckpt = check_plain({"format": _FORMAT, "version": _VERSION, "config_hash": config_hash, **payload})
    buf = io.BytesIO()
    torch.save(ckpt, buf)
    atomic_write(path, lambda f: f.write(buf.getbuffer()))


def load_checkpoint(path: str | os.PathLike, config_hash: str | None = None) -> dict[str, Any]:
    """Read a checkpoint (no code in it runs); with ``config_hash``, refuse one written with
    another config."""
    path = Path(path)
    restart = _RESTART.format(path=path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}; start the run without --resume")
    try:
        ckpt = load_tensors(path)
    except UnsafeFileError as err:
        raise CheckpointError(
            f"{err}. A checkpoint written by dell-rl before checkpoint version {_VERSION} looks "
            f"like this (it kept numpy arrays): {restart}. A file from elsewhere: do not open it "
            "with torch.load(weights_only=False)"
        ) from None
    except UnreadableFileError as err:
        raise CheckpointError(f"{err}; it is not a readable checkpoint: {restart}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != _FORMAT:
        raise CheckpointError(f"{path} is not a dell-rl lifelong checkpoint")
    if ckpt.get("version") != _VERSION:
        raise CheckpointError(
            f"{path} has checkpoint version {ckpt.get('version')}, this dell-rl reads version "
            f"{_VERSION} (tensors and plain values only, safe to open): {restart}"
        )
    if config_hash is not None and ckpt.get("config_hash") != config_hash:
        raise CheckpointError(
            f"{path} was written with another config (hash {ckpt.get('config_hash')}, this run "
            f"{config_hash}); resume with the config it was written with, or start a new run "
            "directory"
        )
    return ckpt
