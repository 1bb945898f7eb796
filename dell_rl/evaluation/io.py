"""Atomic JSON output: a result file is either complete or absent, never half-written.

Example:
    >>> import json, os, tempfile
    >>> from dell_rl.evaluation.io import write_json_atomic
    >>> path = os.path.join(tempfile.mkdtemp(), "sub", "result.json")
    >>> write_json_atomic(path, {"summary": {"success_rate": 100.0}})
    >>> json.load(open(path))["summary"]["success_rate"]
    100.0
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path

__all__ = ["write_json_atomic"]


def _finite(obj):
    """Refuse NaN / inf: JSON has no spelling for them and a reader would choke or lie."""
    if isinstance(obj, float) and not math.isfinite(obj):
        raise ValueError(f"refusing to write a non-finite number ({obj}) to JSON")
    if isinstance(obj, dict):
        for v in obj.values():
            _finite(v)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            _finite(v)


def write_json_atomic(path: str | os.PathLike, obj) -> None:
    """Write ``obj`` as indented JSON to ``path`` via a temp file and ``os.replace``.

    Parent folders are created. On any error the target is left as it was.
    """
    _finite(obj)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(obj, indent=2, allow_nan=False) + "\n"
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
