"""Reading ``torch.save`` files without running their code: tensors and plain values only.

A pickle rebuilds objects by calling whatever functions it names (``os.system`` included), so
a checkpoint or state file opened with ``torch.load(weights_only=False)`` runs code chosen by
whoever wrote it. dell-rl's own files hold only tensors and JSON-like values (``dict``,
``list``, ``tuple``, ``str``, ``int``, ``float``, ``bool``, ``None``), which torch's
weights-only unpickler rebuilds without calling anything else; :func:`load_tensors` reads with
it, and :func:`check_plain` refuses, at write time, a value that it could not read back.
No type is allow-listed with ``torch.serialization.add_safe_globals``: the writers convert
(numpy arrays to tensors, numpy scalars to Python numbers) instead.

Example:
    >>> import os, tempfile, torch
    >>> from dell_rl.data.safe_load import UnsafeFileError, load_tensors
    >>> path = os.path.join(tempfile.mkdtemp(), "state.pt")
    >>> torch.save({"w": torch.ones(2), "step": 3}, path)
    >>> load_tensors(path)["step"]
    3
    >>> class Evil:
    ...     def __reduce__(self):
    ...         return (os.system, ("echo pwned",))
    >>> torch.save({"w": Evil()}, path)
    >>> load_tensors(path)
    Traceback (most recent call last):
    ...
    dell_rl.data.safe_load.UnsafeFileError: ... holds Python objects that only an unsafe load rebuilds (posix.system); reading it could run code, ...
"""

from __future__ import annotations

import os
import pickle
import re
import warnings
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["UnreadableFileError", "UnsafeFileError", "check_plain", "load_tensors"]

_PLAIN = (str, int, float, bool, type(None), bytes, torch.dtype, torch.device, torch.Size)


class UnsafeFileError(ValueError):
    """A ``torch.save`` file naming Python callables or classes beyond tensors and plain values:
    reading it could run code, so it is not read.

    Attributes:
        path: the file.
        names: the globals it names (e.g. ``["posix.system"]``, ``["numpy.ndarray", ...]``).
    """

    def __init__(self, path: Path, names: list[str]) -> None:
        self.path, self.names = path, names
        super().__init__(
            f"{path} holds Python objects that only an unsafe load rebuilds ({', '.join(names)}); "
            "reading it could run code, so dell-rl does not read it"
        )


class UnreadableFileError(ValueError):
    """A file that is not a complete ``torch.save`` file (empty, truncated, another format)."""


def load_tensors(path: str | os.PathLike) -> Any:
    """``torch.load(path, weights_only=True)`` on the CPU; errors name the file.

    Raises:
        UnsafeFileError: the file names other globals than tensors and plain containers
            (a pickle whose ``__reduce__`` calls a function, numpy arrays, arbitrary classes);
            nothing of it is executed.
        UnreadableFileError: empty, truncated or not a ``torch.save`` file.
    """
    path = Path(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "pickle protocol 4" on raw pickles
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises RuntimeError, EOFError, KeyError, ... on bad bytes
        names = _unsafe_globals(path, err) if isinstance(err, pickle.UnpicklingError) else []
        if names:
            raise UnsafeFileError(path, names) from None
        what = "empty" if path.stat().st_size == 0 else "truncated or not a torch.save file"
        raise UnreadableFileError(f"{path} is {what} ({type(err).__name__}: {_first_line(err)})") from None


def check_plain(obj: Any, where: str = "") -> Any:
    """``obj`` with numpy scalars turned into Python numbers; raises ``TypeError`` naming the
    path inside ``obj`` of anything :func:`load_tensors` could not read back.

    Example:
        >>> import numpy as np, torch
        >>> check_plain({"sr": [np.float64(50.0)], "w": torch.zeros(1)})["sr"]
        [50.0]
        >>> check_plain({"study": {"anchors": [np.zeros(2)]}})
        Traceback (most recent call last):
        ...
        TypeError: study/anchors/0 is a numpy.ndarray; store a torch.Tensor (torch.from_numpy) or plain values
    """
    if isinstance(obj, torch.Tensor):
        return obj
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, _PLAIN):
        return obj
    if type(obj) in (dict, OrderedDict):
        out = type(obj)((k, check_plain(v, f"{where}/{k}" if where else str(k))) for k, v in obj.items())
        if hasattr(obj, "_metadata"):  # a module state_dict's per-module versions
            out._metadata = obj._metadata
        for k in obj:
            if not isinstance(k, (str, int)):
                raise TypeError(f"{where or 'the value'} has a key of type {type(k).__name__}; use str or int keys")
        return out
    if type(obj) in (list, tuple):
        return type(obj)(check_plain(v, f"{where}/{i}" if where else str(i)) for i, v in enumerate(obj))
    kind = f"{type(obj).__module__}.{type(obj).__qualname__}".removeprefix("builtins.")
    raise TypeError(f"{where or 'the value'} is a {kind}; store a torch.Tensor (torch.from_numpy) or plain values")


def _unsafe_globals(path: Path, err: Exception) -> list[str]:
    try:
        names = torch.serialization.get_unsafe_globals_in_checkpoint(path)
    except Exception:  # not a zip checkpoint (a raw pickle): read the name from torch's message
        names = []
    return names or sorted(set(re.findall(r"GLOBAL ([\w.]+)", str(err))))


def _first_line(err: Exception) -> str:
    text = str(err).strip()
    return text.splitlines()[0][:200] if text else type(err).__name__
