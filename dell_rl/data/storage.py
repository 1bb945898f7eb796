"""Task storages: one ability's frames on disk, a ``LazyMemmapStorage`` plus ``meta.json``.

Layout of a task storage directory (``<out>/<ability>/``)::

    meta.json      ability, seeds, frames, episodes, config hash, versions, contract version
    storage/       the LazyMemmapStorage scratch directory (TensorDict memmap files)

Frames are 1-D (one row per env step, batch ``[T]``), keys of the contract
(:mod:`dell_rl.data.keys`) plus ``action``, ``source``, ``round`` and ``next/{reward, done,
terminated, truncated}``; the next observation is not stored (row ``t + 1`` holds it).

**Commit protocol.** ``meta.json`` is the commit record: :meth:`TaskStorage.append` writes the
rows of whole episodes into the memmap files first, then rewrites ``meta.json`` atomically
(temporary file + ``os.replace``). Rows past ``meta["frames"]`` are never read, so a process
killed at any point leaves a storage that opens with the episodes of its last commit, and a
resumed collection overwrites the partial rows.

Opening checks ``meta.json`` (present, valid JSON, this key-contract version, the fields it
needs), the memmap files (present, of the size their shape needs, only ``.memmap`` files and
``meta.json`` records: a pickled field, which torchrl would unpickle, is refused before anything
is loaded), that the loaded columns have the dtypes and shapes ``meta.json`` lists, that the
committed rows of float columns are finite, and that the episode ids in the rows agree with
``meta.json``; any failure raises :class:`StorageError` naming the file and what to do.

Example:
    >>> import tempfile, torch
    >>> from tensordict import TensorDict
    >>> from dell_rl.data.keys import EGO_FEATURES
    >>> from dell_rl.data.storage import TaskStorage
    >>> root = tempfile.mkdtemp() + "/Merge"
    >>> st = TaskStorage.create(root, "Merge", capacity=100)
    >>> ep = TensorDict({"obs": {"ego": torch.zeros(5, len(EGO_FEATURES))}, "episode": torch.full((5,), 7),
    ...                  "step": torch.arange(5)}, [5])
    >>> st.append(ep, episodes=[(7, 123, 5)])
    >>> st = TaskStorage.open(root)
    >>> len(st), st.meta["episodes"], st.episode_ids
    (5, 1, [7])
    >>> st[:]["step"].tolist()
    [0, 1, 2, 3, 4]
"""

from __future__ import annotations

import glob
import json
import os
import shutil
import tempfile
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

from dell_rl.data import keys
from dell_rl.data.atomic import write_json_atomic
from dell_rl.data.keys import CONTRACT_VERSION
from dell_rl.data.provenance import dist_version

__all__ = ["TaskStorage", "StorageError", "building", "check_new_storage", "read_meta", "disk_usage",
           "frames_schema", "FORMAT", "META_FILE", "STORAGE_DIR"]

FORMAT = "dell-rl task storage"
META_FILE = "meta.json"
STORAGE_DIR = "storage"
_TORCHRL_META = "storage_metadata.json"  # torchrl's own checkpoint record (its "len")
_BUILD_SUFFIX = ".build"  # building(): the temporary sibling a storage is built in
_REQUIRED = ("format", "contract_version", "ability", "task", "capacity", "frames", "episodes",
             "episode_ids", "episode_lengths", "seeds", "next_route", "rounds")


class StorageError(RuntimeError):
    """A task storage that cannot be used: missing, truncated, corrupted or of another contract."""


def _key_name(key) -> str:
    return key if isinstance(key, str) else "/".join(key)


def _schema(td: TensorDictBase) -> dict[str, dict]:
    """``{"obs/bev": {"shape": [...], "dtype": "float32"}, ...}`` of a 1-D TensorDict's leaves."""
    out = {}
    for key, value in td.items(include_nested=True, leaves_only=True):
        out[_key_name(key)] = {"shape": list(value.shape[1:]), "dtype": str(value.dtype).replace("torch.", "")}
    return dict(sorted(out.items()))


@contextmanager
def building(root: str | os.PathLike) -> Iterator[Path]:
    """A temporary sibling directory to build a new task storage (or any directory) in: renamed
    to ``root`` when the block ends, removed when it raises, so ``root`` is complete or absent.
    ``root`` may exist as an empty directory. A build killed before it ended (SIGKILL, power
    loss) leaves its hidden ``.<name>.*.build`` sibling, which :meth:`TaskStorage.open` refuses
    and the next build of ``root`` removes.

    Example:
        >>> import tempfile
        >>> from pathlib import Path
        >>> root = Path(tempfile.mkdtemp()) / "Merge"
        >>> with building(root) as tmp:
        ...     _ = (tmp / "meta.json").write_text("{}")
        >>> sorted(p.name for p in root.iterdir()), [p.name for p in root.parent.iterdir()]
        (['meta.json'], ['Merge'])
    """
    root = Path(root)
    root.parent.mkdir(parents=True, exist_ok=True)
    for stale in root.parent.glob(f".{glob.escape(root.name)}.*{_BUILD_SUFFIX}"):
        shutil.rmtree(stale, ignore_errors=True)  # left by a killed build of the same root
    tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.", suffix=_BUILD_SUFFIX, dir=root.parent))
    try:
        yield tmp
        os.replace(tmp, root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def check_new_storage(root: str | os.PathLike) -> Path:
    """``root`` as a :class:`~pathlib.Path` if a new storage may be built there (absent or an
    empty directory); raises :class:`StorageError` otherwise, before any input is read."""
    root = Path(root)
    if root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise StorageError(f"{root} already exists and is not empty; delete it or choose another STORAGE_DIR")
    return root


class TaskStorage:
    """The frames of one ability on disk; use :meth:`create` or :meth:`open`, not the constructor.

    Attributes:
        root: the task storage directory.
        meta: the contents of ``meta.json`` (the last commit).
        storage: the ``LazyMemmapStorage`` (``len(storage) == meta["frames"]``).
    """

    def __init__(self, root: Path, meta: dict, storage: LazyMemmapStorage):
        self.root = root
        self.meta = meta
        self.storage = storage

    # --- construction ------------------------------------------------------------------------
    @classmethod
    def create(
        cls,
        root: str | os.PathLike,
        ability: str,
        capacity: int,
        *,
        env_config: Mapping | None = None,
        config_hash: str | None = None,
        target_frames: int | None = None,
        overwrite: bool = False,
    ) -> TaskStorage:
        """A new, empty task storage of ``ability`` with room for ``capacity`` frames.

        An existing storage with committed frames is refused unless ``overwrite``; leftovers of
        a creation that never committed a frame are replaced.
        """
        root = Path(root)
        task = keys.task_id(ability)
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        if (root / META_FILE).exists() and not overwrite:
            try:
                frames = json.loads((root / META_FILE).read_text()).get("frames", 0)
            except (json.JSONDecodeError, OSError, AttributeError):
                frames = None
            if frames != 0:
                raise StorageError(
                    f"{root} already holds a task storage ({root / META_FILE}); resume it, "
                    "or delete the directory (or choose another --out) to collect anew"
                )
        if root.exists():
            shutil.rmtree(root / STORAGE_DIR, ignore_errors=True)
            (root / META_FILE).unlink(missing_ok=True)
        (root / STORAGE_DIR).mkdir(parents=True, exist_ok=True)
        now = time.time()
        meta = {
            "format": FORMAT,
            "contract_version": CONTRACT_VERSION,
            "package_version": dist_version("dell-rl"),
            "torchrl_version": dist_version("torchrl"),
            "ability": ability,
            "task": task,
            "capacity": int(capacity),
            "target_frames": None if target_frames is None else int(target_frames),
            "frames": 0,
            "episodes": 0,
            "episode_ids": [],
            "episode_lengths": [],
            "seeds": [],
            "next_route": 0,
            "rounds": [],
            "complete": False,
            "env_config": dict(env_config or {}),
            "config_hash": config_hash,
            "keys": {},
            "created": now,
            "updated": now,
        }
        write_json_atomic(root / META_FILE, meta)
        storage = LazyMemmapStorage(capacity, scratch_dir=root / STORAGE_DIR, existsok=True)
        return cls(root, meta, storage)

    @classmethod
    def open(cls, root: str | os.PathLike) -> TaskStorage:
        """Open a task storage, checking it (see the module doc); :meth:`append` continues it."""
        root = Path(root)
        meta = read_meta(root)
        storage = LazyMemmapStorage(meta["capacity"], scratch_dir=root / STORAGE_DIR, existsok=True)
        if meta["frames"] > 0:
            sdir = root / STORAGE_DIR
            _check_files(sdir, meta)
            record = sdir / _TORCHRL_META
            try:
                have = json.loads(record.read_text())
            except (OSError, json.JSONDecodeError):
                have = None
            if have != _torchrl_record(meta["frames"]):
                if not os.access(sdir, os.W_OK):
                    raise StorageError(f"{record} disagrees with {root / META_FILE} and the directory is read-only")
                _write_torchrl_record(sdir, meta["frames"])  # repair: meta.json is the commit record
            try:
                storage.loads(sdir)
            except Exception as err:
                raise StorageError(
                    f"cannot load the memmap storage {sdir} ({type(err).__name__}: {err}); it is "
                    "corrupted: delete the task directory and collect it again"
                ) from err
            loaded, listed = _schema(storage.get(slice(0, 1))), meta["keys"]
            if loaded != listed:
                diff = "; ".join(f"{k}: stored {loaded.get(k)}, listed {listed.get(k)}"
                                 for k in sorted(set(loaded) | set(listed)) if loaded.get(k) != listed.get(k))
                raise StorageError(
                    f"the columns stored in {sdir} disagree with {root / META_FILE} ({diff}); the "
                    "storage is corrupted: delete the task directory and collect it again"
                )
            ids = storage.get(slice(0, meta["frames"])).get(keys.EPISODE, None)
            if ids is None:
                raise StorageError(f"{sdir} has no '{keys.EPISODE}' column; collect the task again")
            ids = ids.numpy()
            bounds = np.flatnonzero(np.diff(ids)) + 1
            runs = np.split(ids, bounds)
            got = [(int(r[0]), len(r)) for r in runs]
            want_eps = list(zip(meta["episode_ids"], meta["episode_lengths"], strict=True))
            if got != want_eps:
                raise StorageError(
                    f"the episodes stored in {sdir} disagree with {root / META_FILE} "
                    f"({len(got)} runs stored, {len(want_eps)} committed); the storage is "
                    "corrupted: delete the task directory and collect it again"
                )
        return cls(root, meta, storage)

    # --- reading -----------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.meta["frames"])

    def __getitem__(self, index) -> TensorDictBase:
        if isinstance(index, slice):
            index = range(len(self))[index]
            index = slice(index.start, index.stop, index.step)
        return self.storage.get(index)

    @property
    def ability(self) -> str:
        return self.meta["ability"]

    @property
    def episode_ids(self) -> list[int]:
        return list(self.meta["episode_ids"])

    def episode_spans(self) -> list[tuple[int, int, int]]:
        """``(episode_id, first_row, end_row)`` of every stored episode, in storage order."""
        spans, start = [], 0
        for episode, length in zip(self.meta["episode_ids"], self.meta["episode_lengths"], strict=True):
            spans.append((int(episode), start, start + int(length)))
            start += int(length)
        return spans

    def replay_buffer(self, batch_size: int | None = None, sampler=None, **kwargs) -> TensorDictReplayBuffer:
        """A ``TensorDictReplayBuffer`` sampling this storage's frames (read it, don't extend it).

        Example:
            >>> st = TaskStorage.open(root)  # doctest: +SKIP
            >>> st.replay_buffer(batch_size=32).sample()["obs", "bev"].shape  # doctest: +SKIP
            torch.Size([32, 7, 64, 64])
        """
        if len(self) == 0:
            raise StorageError(f"{self.root} holds no frames; collect the task first")
        return TensorDictReplayBuffer(storage=self.storage, batch_size=batch_size, sampler=sampler, **kwargs)

    def info(self) -> dict:
        """Summary for ``dell data info``: ability, frames, episodes, keys, disk size."""
        return {
            "path": str(self.root),
            "ability": self.ability,
            "frames": len(self),
            "episodes": self.meta["episodes"],
            "capacity": self.meta["capacity"],
            "target_frames": self.meta.get("target_frames"),
            "complete": self.meta.get("complete", False),
            "rounds": len(self.meta["rounds"]),
            "contract_version": self.meta["contract_version"],
            "package_version": self.meta.get("package_version"),
            "config_hash": self.meta.get("config_hash"),
            "keys": self.meta["keys"],
            "disk_bytes": disk_usage(self.root),
        }

    # --- writing -----------------------------------------------------------------------------
    def append(self, frames: TensorDictBase | Sequence[TensorDictBase],
               episodes: Iterable[tuple[int, int, int]], next_route: int | None = None) -> None:
        """Write whole episodes and commit them.

        Args:
            frames: 1-D TensorDict of the episodes' frames, episode after episode, or a sequence
                of 1-D TensorDicts written one after the other (e.g. the chunks of each episode,
                without concatenating them first).
            episodes: ``(episode_id, route_seed, length)`` of each episode in ``frames``.
            next_route: the first route index a later collection round may use.
        """
        episodes = [(int(e), int(s), int(n)) for e, s, n in episodes]
        parts = [frames] if isinstance(frames, TensorDictBase) else list(frames)
        if any(p.batch_dims != 1 for p in parts):
            raise ValueError(f"frames must be 1-D; got batches {[tuple(p.shape) for p in parts]}")
        n = sum(p.shape[0] for p in parts)
        if sum(e[2] for e in episodes) != n:
            raise ValueError(
                f"frames must hold the listed episodes; got {n} frames for "
                f"{sum(e[2] for e in episodes)} listed frames"
            )
        known = set(self.meta["episode_ids"])
        dup = [e for e, _, _ in episodes if e in known]
        if dup or len({e for e, _, _ in episodes}) != len(episodes):
            raise ValueError(f"episode ids already in {self.root}: {dup[:5]}")
        start = len(self)
        if start + n > self.meta["capacity"]:
            raise StorageError(
                f"{self.root} has room for {self.meta['capacity']} frames; {start} stored + {n} new "
                "do not fit"
            )
        schema = self.meta["keys"]
        for part in parts:
            if not part.shape[0]:
                continue
            got = _schema(part)
            if schema and got != schema:
                diff = [k for k in set(got) | set(schema) if got.get(k) != schema.get(k)]
                raise ValueError(f"frames do not match the keys of {self.root} (differ: {sorted(diff)})")
            schema = got
        if n:
            at = start
            for part in parts:
                if part.shape[0]:
                    self.storage.set(slice(at, at + part.shape[0]), part)
                    at += part.shape[0]
            _write_torchrl_record(self.root / STORAGE_DIR, start + n)
        meta = dict(self.meta)
        meta["keys"] = schema
        meta["frames"] = start + n
        meta["episode_ids"] = self.meta["episode_ids"] + [e for e, _, _ in episodes]
        meta["episode_lengths"] = self.meta["episode_lengths"] + [k for _, _, k in episodes]
        meta["seeds"] = self.meta["seeds"] + [s for _, s, _ in episodes]
        meta["episodes"] = len(meta["episode_ids"])
        if next_route is not None:
            meta["next_route"] = max(int(next_route), self.meta["next_route"])
        meta["next_route"] = max([meta["next_route"], *(e + 1 for e, _, _ in episodes)])
        meta["updated"] = time.time()
        write_json_atomic(self.root / META_FILE, meta)
        self.meta = meta

    def copy_to(self, root: str | os.PathLike, capacity: int | None = None) -> TaskStorage:
        """A copy of this storage at ``root`` (a new directory) with room for ``capacity``
        frames (default: this storage's), e.g. to append DAgger rounds without touching the
        expert dataset. Built with :func:`building`: a failed copy leaves nothing at ``root``.
        """
        root = Path(root)
        if root.exists():
            raise StorageError(f"{root} already exists; copy the storage into a new directory")
        capacity = max(len(self), 1, int(capacity or self.meta["capacity"]))
        with building(root) as tmp:
            out = TaskStorage.create(tmp, self.ability, capacity, env_config=self.meta["env_config"],
                                     config_hash=self.meta["config_hash"],
                                     target_frames=self.meta["target_frames"])
            seeds = dict(zip(self.meta["episode_ids"], self.meta["seeds"], strict=True))
            spans = self.episode_spans()
            for i in range(0, len(spans), 16):  # a few episodes at a time: bounded memory
                chunk = spans[i:i + 16]
                out.append(self[torch.arange(chunk[0][1], chunk[-1][2])],
                           [(e, seeds[e], b - a) for e, a, b in chunk])
            managed = {"frames", "episodes", "episode_ids", "episode_lengths", "seeds", "keys",
                       "capacity", "contract_version", "format", "created", "updated"}
            out.update_meta(**{k: v for k, v in self.meta.items() if k not in managed},
                            copied_from=str(self.root))
        return TaskStorage.open(root)

    def keep_rounds(self, n: int) -> None:
        """Return to the commit before collection round ``n`` (keep rounds ``0..n-1``).

        Rows of the dropped rounds stay on disk but are never read (the next append overwrites
        them), and the route counter goes back to the dropped round's first route, so a redone
        round drives the same routes. A resumed run uses this to drop a round it is about to
        redo. Nothing happens when the storage has ``n`` rounds or fewer.
        """
        rounds = self.meta["rounds"]
        if n >= len(rounds):
            return
        frames = int(rounds[n]["frames_before"])
        lengths = self.meta["episode_lengths"]
        k = int(np.searchsorted(np.cumsum([0, *lengths]), frames))
        if sum(lengths[:k]) != frames:
            raise StorageError(f"{self.root}: round {n} does not start at an episode boundary")
        meta = {**self.meta, "frames": frames, "episodes": k,
                "episode_ids": self.meta["episode_ids"][:k], "episode_lengths": lengths[:k],
                "seeds": self.meta["seeds"][:k], "rounds": rounds[:n],
                "next_route": int(rounds[n]["first_route"]), "updated": time.time()}
        _write_torchrl_record(self.root / STORAGE_DIR, frames)
        write_json_atomic(self.root / META_FILE, meta)
        self.meta = meta

    def update_meta(self, **fields) -> None:
        """Set top-level ``meta.json`` fields (not the frame bookkeeping) and commit."""
        bad = set(fields) & {"frames", "episodes", "episode_ids", "episode_lengths", "seeds", "keys",
                             "capacity", "contract_version", "format"}
        if bad:
            raise ValueError(f"fields managed by append(): {sorted(bad)}")
        meta = {**self.meta, **fields, "updated": time.time()}
        write_json_atomic(self.root / META_FILE, meta)
        self.meta = meta


def _torchrl_record(frames: int) -> dict:
    """torchrl's ``storage_metadata.json`` for a TensorDict storage of ``frames`` rows, as its
    ``TensorStorageCheckpointer.dumps`` writes it; ``LazyMemmapStorage.loads`` takes the
    storage's length from it."""
    return {"metadata": {}, "is_pytree": False, "len": int(frames)}


def _write_torchrl_record(sdir: Path, frames: int) -> None:
    """Commit torchrl's record of ``frames`` rows in the scratch directory ``sdir``.

    Written by hand, atomically: ``storage.dumps`` writes it in place (a kill could truncate it)
    and refreshes every memmap file's record on each commit.
    """
    write_json_atomic(sdir / _TORCHRL_META, _torchrl_record(frames))


def read_meta(root: str | os.PathLike) -> dict:
    """``meta.json`` of a task storage, checked; raises :class:`StorageError` with the fix."""
    root = Path(root)
    path = root / META_FILE
    if root.name.startswith(".") and root.name.endswith(_BUILD_SUFFIX):
        raise StorageError(
            f"{root} is the unfinished build of a task storage (an import or copy that was killed "
            "before it ended); delete it and run the import again"
        )
    if not root.is_dir():
        raise StorageError(f"no task storage at {root} (not a directory); collect one with `dell collect`")
    if not path.is_file():
        raise StorageError(
            f"no task storage at {root}: {path} is missing; collect it with `dell collect` "
            "(a directory of tasks holds one sub-directory per ability)"
        )
    try:
        meta = json.loads(path.read_text(), parse_constant=_refuse_constant)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        empty = " (empty)" if not path.stat().st_size else ""
        raise StorageError(
            f"{path} is truncated or corrupted{empty} ({err}); delete {root} and collect the task again"
        ) from None
    except ValueError as err:  # NaN / Infinity
        raise StorageError(f"{path} is corrupted ({err}); delete {root} and collect the task again") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise StorageError(f"{path} is not a dell-rl task storage record; delete {root} and collect again")
    version = meta.get("contract_version")
    if version != CONTRACT_VERSION:
        raise StorageError(
            f"{path} was written under key-contract version {version}; this dell-rl reads version "
            f"{CONTRACT_VERSION}: collect the task again (`dell collect --out ...`), or read it with "
            f"the dell-rl version that wrote it ({meta.get('package_version')})"
        )
    missing = [k for k in _REQUIRED if k not in meta]
    if missing:
        raise StorageError(f"{path} lacks fields {missing}; it is corrupted: delete {root} and collect again")
    wrong = [k for k, kind in _FIELD_TYPES.items() if k in meta and not _is(meta[k], kind)]
    if wrong or meta["frames"] > meta["capacity"]:
        what = f"fields of the wrong type: {', '.join(f'{k}={meta[k]!r}' for k in wrong)}" if wrong else \
            f"{meta['frames']} frames for a capacity of {meta['capacity']}"
        raise StorageError(f"{path} has {what}; it is corrupted: delete {root} and collect again")
    if len(meta["episode_ids"]) != meta["episodes"] or sum(meta["episode_lengths"]) != meta["frames"]:
        raise StorageError(f"{path} is inconsistent (episodes/frames do not add up); delete {root} and collect again")
    return meta


#: meta.json fields and their JSON types ("int": a non-negative integer; "ints": a list of them)
_FIELD_TYPES = {"ability": "str", "task": "int", "capacity": "int", "frames": "int", "episodes": "int",
                "episode_ids": "ints", "episode_lengths": "ints", "seeds": "list", "next_route": "int",
                "rounds": "list", "keys": "dict"}


def _is(value, kind: str) -> bool:
    def count(v):
        return isinstance(v, int) and not isinstance(v, bool) and v >= 0

    return {"str": isinstance(value, str), "int": count(value), "list": isinstance(value, list),
            "ints": isinstance(value, list) and all(map(count, value)), "dict": isinstance(value, dict)}[kind]


def _refuse_constant(name: str):
    raise ValueError(f"it holds {name}, which is not a number")


def _interrupted_record_write(path: Path) -> bool:
    """``path`` is the temporary file of an :func:`~dell_rl.data.atomic.atomic_write` of one of
    the storage's JSON records (``.meta.json.<random>.tmp``) that a kill cut short."""
    return path.is_file() and path.suffix == ".tmp" and any(
        path.name.startswith(f".{name}.") for name in ("meta.json", Path(_TORCHRL_META).name))


def _check_files(sdir: Path, meta: dict) -> None:
    """Only memmap files and records below ``sdir`` (nothing that loading would unpickle);
    every memmap file of ``meta["keys"]`` exists with the size its shape needs and holds finite
    values in its committed rows."""
    if not (sdir / "meta.json").is_file():
        raise StorageError(f"{sdir / 'meta.json'} is missing; the storage is corrupted: collect the task again")
    for path in sorted(sdir.rglob("*")):
        if _interrupted_record_write(path):
            continue  # a SIGKILL during atomic_write leaves it; nothing ever reads it
        if path.is_file() and path.suffix != ".memmap" and path.name != "meta.json" and path != sdir / _TORCHRL_META:
            raise StorageError(
                f"{path} is not part of a dell-rl task storage (it holds only .memmap files and "
                "meta.json records; a pickled field there would run code when the storage is "
                f"loaded, so it is not loaded): delete {sdir.parent} and collect the task again, or "
                "get the storage from a source you trust"
            )
    for name, spec in meta["keys"].items():
        path = sdir.joinpath(*name.split("/")).with_name(name.split("/")[-1] + ".memmap")
        dtype = getattr(torch, str(spec.get("dtype")) if isinstance(spec, dict) else "", None)
        shape = spec.get("shape") if isinstance(spec, dict) else None
        if not isinstance(dtype, torch.dtype) or not isinstance(shape, list) or not all(
                isinstance(d, int) and d >= 0 for d in shape):
            raise StorageError(f"{sdir.parent / META_FILE} lists key {name} as {spec!r}, not a dtype and a shape; "
                               f"it is corrupted: delete {sdir.parent} and collect again")
        itemsize = torch.empty((), dtype=getattr(torch, spec["dtype"])).element_size()
        want = meta["capacity"] * int(np.prod(spec["shape"], dtype=np.int64)) * itemsize
        if not path.is_file():
            raise StorageError(f"{path} is missing; the storage is corrupted: delete {sdir.parent} and collect again")
        size = path.stat().st_size
        if size < want:
            raise StorageError(
                f"{path} is truncated ({size} of {want} bytes); delete {sdir.parent} and collect the task again"
            )
        if spec["dtype"] in _FLOATS:
            _check_finite(path, np.dtype(spec["dtype"]), tuple(spec["shape"]), meta, sdir.parent)


_FLOATS = ("float16", "float32", "float64")


def _check_finite(path: Path, dtype: np.dtype, shape: tuple, meta: dict, root: Path, chunk: int = 65536) -> None:
    """Raise :class:`StorageError` at the first committed row of ``path`` with a NaN or inf
    (read in chunks of rows: float columns are small next to the uint8 BEV, which is skipped)."""
    frames = int(meta["frames"])
    if not frames:
        return
    data = np.memmap(path, dtype=dtype, mode="r", shape=(int(meta["capacity"]), *shape))
    for start in range(0, frames, chunk):
        rows = np.asarray(data[start:min(start + chunk, frames)]).reshape(-1, max(1, int(np.prod(shape))))
        bad = ~np.isfinite(rows).all(axis=1)
        if bad.any():
            row = start + int(np.argmax(bad))
            raise StorageError(
                f"{path} holds NaN or inf values (first at row {row}); the storage is corrupted: "
                f"delete {root} and collect the task again"
            )


def disk_usage(path: str | os.PathLike) -> int:
    """Bytes actually allocated on disk under ``path`` (memmap files are sparse until written)."""
    total = 0
    for p in Path(path).rglob("*"):
        if p.is_file():
            st = p.stat()
            total += getattr(st, "st_blocks", 0) * 512 or st.st_size
    return total


def frames_schema(td: TensorDictBase) -> dict[str, dict]:
    """Public alias of the per-key ``{"shape", "dtype"}`` summary of a 1-D TensorDict."""
    return _schema(td)

