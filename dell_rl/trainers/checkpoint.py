"""Atomic checkpoints of a lifelong run: one file, replaced whole, never half-written.

A checkpoint (``RUN_DIR/checkpoint.pt``) holds everything a resumed run needs to end with the
results an uninterrupted run of the same seed gives: model (with its DPMMs), optimizer and LR
schedule of the stage in progress, strategy state, torch RNG, progress (task, stage, next epoch,
counters) and the study's results so far. It is written with :func:`torch.save` into a temporary
file, then renamed over the old one (:func:`dell_rl.data.atomic.atomic_write`).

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

__all__ = ["CHECKPOINT_FILE", "CheckpointError", "load_checkpoint", "save_checkpoint"]

CHECKPOINT_FILE = "checkpoint.pt"
_FORMAT = "dell-rl lifelong checkpoint"
_VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be resumed: missing, corrupted, or from another config."""


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any], config_hash: str) -> None:
    """Write ``payload`` (plus format, version and ``config_hash``) atomically to ``path``."""
    buf = io.BytesIO()
    torch.save({"format": _FORMAT, "version": _VERSION, "config_hash": config_hash, **payload}, buf)
    atomic_write(path, lambda f: f.write(buf.getbuffer()))


def load_checkpoint(path: str | os.PathLike, config_hash: str | None = None) -> dict[str, Any]:
    """Read a checkpoint; with ``config_hash``, refuse one written with another config."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}; start the run without --resume")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:
        raise CheckpointError(
            f"{path} is not a readable checkpoint ({err}); delete it and start the run again"
        ) from err
    if not isinstance(ckpt, dict) or ckpt.get("format") != _FORMAT:
        raise CheckpointError(f"{path} is not a dell-rl lifelong checkpoint")
    if ckpt.get("version") != _VERSION:
        raise CheckpointError(
            f"{path} has checkpoint version {ckpt.get('version')}, this dell-rl reads {_VERSION}"
        )
    if config_hash is not None and ckpt.get("config_hash") != config_hash:
        raise CheckpointError(
            f"{path} was written with another config (hash {ckpt.get('config_hash')}, this run "
            f"{config_hash}); resume with the config it was written with, or start a new run "
            "directory"
        )
    return ckpt
