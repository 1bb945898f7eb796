"""Crafted input files for the "opening a file runs no code" tests."""

import io
import os

import numpy as np


class WritesAFile:
    """An object whose pickle, when loaded, writes the file ``path`` (an attacker's ``os.system``).

    Example:
        >>> import pickle, tempfile
        >>> path = tempfile.mkdtemp() + "/pwned"
        >>> pickle.loads(pickle.dumps(WritesAFile(path))), os.path.exists(path)
        (0, True)
    """

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (os.system, (f"touch {self.path}",))


def npz_bytes(marker, **arrays) -> bytes:
    """An ``.npz`` of ``arrays`` plus an object array whose pickle writes ``marker``."""
    buf = io.BytesIO()
    np.savez(buf, **arrays, evil=np.array([WritesAFile(marker)], dtype=object))
    return buf.getvalue()
