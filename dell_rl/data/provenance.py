"""Provenance of a result: versions of Python, dell-rl and its dependencies, the git commit.

Example:
    >>> from dell_rl.data.provenance import versions
    >>> sorted(versions())[:3]
    ['dell-rl', 'git_commit', 'git_dirty']
"""

from __future__ import annotations

import platform
import subprocess
from importlib import metadata
from pathlib import Path

__all__ = ["dist_version", "versions"]

_DISTS = ("dell-rl", "torch", "torchrl", "tensordict", "gymnasium", "highway-env", "numpy")


def dist_version(dist: str) -> str | None:
    """The installed version of distribution ``dist`` (None when absent)."""
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=Path(__file__).resolve().parent,
                             capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout if out.returncode == 0 else None


def versions() -> dict:
    """Versions of Python, the platform, dell-rl and its dependencies; the git commit and
    whether tracked files differ from it (None outside a git checkout)."""
    out = {"python": platform.python_version(), "platform": platform.platform()}
    for dist in _DISTS:
        out[dist] = dist_version(dist)
    commit = _git("rev-parse", "HEAD")
    out["git_commit"] = commit.strip() if commit else None
    status = _git("status", "--porcelain", "--untracked-files=no")
    out["git_dirty"] = None if status is None else bool(status.strip())
    return out
