"""A plain episode layout ⇄ task storages, so a user's own driving logs can enter the pipeline.

The layout is one ``.npz`` file per episode in a directory. Each array is named after its key in
the contract (:mod:`dell_rl.data.keys`) with ``/`` between levels and has the episode length as
its first dimension::

    episode_0000.npz
        obs/bev              uint8   [T, 7, 64, 64]  (or float32 in [0, 1]: encoded, keys.encode_bev)
        obs/objects          float32 [T, 16, 10]
        obs/ego              float32 [T, 12]
        expert/waypoints     float32 [T, 10, 2]
        expert/target_speed  float32 [T]             (m/s, the expert's continuous target)
        expert/action        float32 [T, 2]          (optional, like every aux/* key)
        aux/bev_semantic     uint8   [T, 32, 32]     (optional: class indices)
        action               float32 [T, 2]          (optional: what was executed)

The ``obs/*`` keys and ``expert/waypoints`` / ``expert/target_speed`` are required; shapes
must be the same in every file. ``task``, ``episode`` (file order), ``step`` and ``source``
(0 = expert drove) are filled in. :func:`export_npz` writes a storage in this layout.

Example:
    >>> import tempfile, numpy as np
    >>> from dell_rl.data.keys import EGO_FEATURES
    >>> from dell_rl.data.npz_io import import_npz
    >>> d = tempfile.mkdtemp()
    >>> T = 5
    >>> np.savez(d + "/ep0.npz", **{"obs/bev": np.zeros((T, 7, 64, 64), np.float32),
    ...     "obs/objects": np.zeros((T, 16, 10), np.float32), "obs/ego": np.zeros((T, len(EGO_FEATURES)), np.float32),
    ...     "expert/waypoints": np.zeros((T, 10, 2), np.float32),
    ...     "expert/target_speed": np.full(T, 7.5, np.float32)})
    >>> st = import_npz(d, d + "/storage/Merge", "Merge")
    >>> len(st), st.episode_ids
    (5, [0])
"""

from __future__ import annotations

import io
import os
import zipfile
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from dell_rl.data import keys
from dell_rl.data.atomic import atomic_write
from dell_rl.data.storage import StorageError, TaskStorage, building, check_new_storage

_SEP = "/"
REQUIRED = (keys.OBS_BEV, keys.OBS_OBJECTS, keys.OBS_EGO, keys.EXPERT_WAYPOINTS, keys.EXPERT_TARGET_SPEED)
OPTIONAL = (keys.EXPERT_ACTION, keys.AUX_BEV_SEMANTIC, keys.AUX_BOXES, keys.AUX_BOXES_MASK, keys.ACTION)
_NAMES = {_SEP.join(k) if isinstance(k, tuple) else k: k for k in REQUIRED + OPTIONAL}


def import_npz(src_dir: str | os.PathLike, storage_dir: str | os.PathLike, ability: str) -> TaskStorage:
    """A new task storage of ``ability`` from a directory of episode ``.npz`` files (sorted by name)."""
    keys.task_id(ability)
    check_new_storage(storage_dir)
    files = sorted(Path(src_dir).glob("*.npz"))
    if not files:
        raise FileNotFoundError(f"no .npz episode files in {src_dir}")
    episodes, shapes = [], None
    for i, path in enumerate(files):
        arrays = read_npz(path)
        unknown = sorted(set(arrays) - set(_NAMES))
        missing = [n for n in (_SEP.join(k) for k in REQUIRED) if n not in arrays]
        if unknown or missing:
            raise StorageError(
                f"{path}: " + (f"unknown arrays {unknown} " if unknown else "") + (f"missing {missing} " if missing else "")
                + f"(valid names: {', '.join(_NAMES)})"
            )
        lengths = {name: a.shape[0] if a.ndim else None for name, a in arrays.items()}
        if len(set(lengths.values())) != 1 or None in lengths.values():
            raise StorageError(f"{path}: arrays must share their first (time) dimension; got {lengths}")
        ep_shapes = {name: a.shape[1:] for name, a in arrays.items()}
        if shapes is not None and ep_shapes != shapes:
            raise StorageError(f"{path}: shapes {ep_shapes} differ from the first file's {shapes}")
        shapes = ep_shapes
        n = next(iter(lengths.values()))
        try:
            for name, a in arrays.items():
                keys.check_frames(name, a)
            arrays["obs/bev"] = keys.encode_bev(arrays["obs/bev"])
            keys.check_target_speed(arrays["expert/target_speed"])
        except ValueError as err:
            raise StorageError(f"{path}: {err}") from None
        fields = {name: torch.from_numpy(np.ascontiguousarray(a, dtype=keys.STORED_DTYPES[name]))
                  for name, a in arrays.items()}
        fields[keys.TASK] = torch.full((n,), keys.task_id(ability), dtype=torch.int64)
        fields[keys.EPISODE] = torch.full((n,), i, dtype=torch.int64)
        fields[keys.STEP] = torch.arange(n, dtype=torch.int64)
        fields[keys.SOURCE] = torch.zeros(n, dtype=torch.int64)
        episodes.append(TensorDict(fields, batch_size=[n]).unflatten_keys(_SEP))
    total = sum(e.shape[0] for e in episodes)
    with building(storage_dir) as tmp:  # complete or absent, even if the import is killed
        st = TaskStorage.create(tmp, ability, capacity=max(total, 1), target_frames=total)
        st.append(torch.cat(episodes), [(i, -1, e.shape[0]) for i, e in enumerate(episodes)])
        st.update_meta(complete=True, imported_from=str(src_dir))
        del st
    return TaskStorage.open(storage_dir)


def read_npz(source: str | os.PathLike | bytes, where: str | os.PathLike | None = None) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` file (or its bytes), numeric only: ``allow_pickle`` stays off,
    so an object array (a pickle, which could run code) is refused, not loaded.

    Raises:
        StorageError: naming ``where`` (default: the file): empty, truncated or not an ``.npz``
            file, or pickled arrays in it.

    Example:
        >>> import io, numpy as np
        >>> buf = io.BytesIO()
        >>> np.savez(buf, a=np.arange(3), b=np.array([{"x": 1}], dtype=object))
        >>> read_npz(buf.getvalue(), "frame 0")
        Traceback (most recent call last):
        ...
        dell_rl.data.storage.StorageError: frame 0 holds pickled (object) arrays; reading them could run code, so they are not read: save numeric arrays
    """
    where = where if where is not None else source
    try:
        z = np.load(io.BytesIO(source) if isinstance(source, bytes) else source)
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise StorageError(f"{where} is a single .npy array, not an .npz file of named arrays (np.savez)")
        with z:
            return {name: z[name] for name in z.files}
    except ValueError as err:
        if "Object arrays" in str(err):
            raise StorageError(f"{where} holds pickled (object) arrays; reading them could run code, "
                               "so they are not read: save numeric arrays") from None
        if "pickled (object) data" in str(err):
            raise StorageError(f"{where} is not an .npz file (numpy would read it as a pickle, which "
                               "could run code; it is not read): write it with np.savez") from None
        raise StorageError(f"{where} is not a readable .npz file ({err})") from None
    except (OSError, EOFError, zipfile.BadZipFile, KeyError) as err:
        empty = isinstance(source, bytes) and not source or not isinstance(source, bytes) and not os.path.getsize(source)
        what = "empty" if empty else "truncated or not an .npz file"
        raise StorageError(f"{where} is {what} ({type(err).__name__}: {err}); write it again with np.savez") from None


def export_npz(storage_dir: str | os.PathLike, out_dir: str | os.PathLike) -> list[Path]:
    """Write a task storage as one ``.npz`` per episode (the layout :func:`import_npz` reads)."""
    st = TaskStorage.open(storage_dir)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    frames = st[:]
    written = []
    for episode, start, end in st.episode_spans():
        ep = frames[start:end]
        arrays = {name: ep.get(key).numpy() for name, key in _NAMES.items() if key in ep.keys(True)}
        path = out / f"episode_{episode:08d}.npz"
        atomic_write(path, lambda f, arrays=arrays: np.savez(f, **arrays))
        written.append(path)
    return written
