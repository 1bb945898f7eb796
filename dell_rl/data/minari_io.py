"""Minari-style datasets ⇄ task storages, so driving logs kept for Minari tools enter the pipeline.

A Minari dataset is a directory ``<root>/<dataset_id>/`` holding ``data/main_data.hdf5`` (and,
since Minari 0.5, ``data/metadata.json``). The HDF5 file has one group per episode::

    episode_<id>/                 attrs: id, total_steps, seed (optional)
        observations/             a dataset, or a group (Dict space) of datasets / groups, [T+1, ...]
            bev                   uint8   [T+1, 7, 64, 64]       -> obs/bev (float in [0, 1]: encoded)
            objects               float32 [T+1, 16, 10]          -> obs/objects
            ego                   float32 [T+1, 12]              -> obs/ego
        actions                   float32 [T, 2]                 -> action
        rewards                   float   [T]                    -> next/reward       [T, 1]
        terminations              bool    [T]                    -> next/terminated   [T, 1]
        truncations               bool    [T]                    -> next/truncated    [T, 1]
        infos/                    a group like observations, [T+1, ...] or [T, ...]
            expert/waypoints      float32 [., 10, 2]             -> expert/waypoints   (required)
            expert/target_speed   float   [.] (m/s)              -> expert/target_speed (required)
            expert/action         float32 [., 2]                 -> expert/action      (optional)
            aux/bev_semantic, aux/boxes, aux/boxes_mask          -> aux/*              (optional)
            source, round, step   int     [.]                    -> the same keys      (optional)
            episode               int     [.] (constant)         -> episode            (optional)

:data:`DEFAULT_KEY_MAP` is this table (contract key → path inside the episode group); the
``key_map`` argument of :func:`import_minari` overrides entries (a path, or ``None`` to skip an
optional key), so data under other names converts without renaming it. Infos stored by recent
Minari as one JSON string per step (a string dataset ``infos``) are read too. A dataset recorded
with ``minari.DataCollector`` around a dell env (``gym.make("dell/Merge-v0")``, whose observation
is the whole contract ``{"obs": ..., "expert": ..., "aux": ...}``) is recognised by its
``observations/obs`` group and read with :data:`COLLECTOR_KEY_MAP` (``observations/obs/bev``,
``observations/expert/waypoints``, ...) instead.

:func:`import_minari` drops the final observation (and the final info when infos have ``T + 1``
entries: entry ``t`` belongs to observation ``t``), casts to the contract dtypes, fills ``task``
(from the ability), ``episode`` (``infos/episode`` where the file has it, else the Minari
episode id), ``step`` (``0..T-1``) and ``source`` (0 = expert drove) unless the file has them,
and sets ``next/done = terminated | truncated``. It reads and checks every episode before it
writes anything and builds the storage in a temporary directory renamed into place, so a failed
import leaves no storage behind.

:func:`export_minari` writes a storage in this layout under ``OUT_DIR/<dataset_id>/data/``:
episodes numbered ``episode_0 .. episode_{N-1}`` as Minari's loader requires (the storage's
episode id travels per step in ``infos/episode``, its route seed in the group attribute
``seed``), the final observation and info as a copy of the last stored frame (a storage does not
keep the observation after the last step) and every other stored key under ``infos/``. Minari
reads all of it (``minari.load_dataset``, ``EpisodeData``) and writes it back unchanged
(``minari.create_dataset_from_buffers`` with the episodes it read), so those data survive a
rewrite by Minari and import exactly. ``metadata.json`` also records under ``dell_rl`` the key map
the export used and the storage's ``meta.json``: :func:`import_minari` then restores keys outside
:data:`DEFAULT_KEY_MAP` and the meta fields config hash, env config and rounds (a copy made with
Minari keeps them if it carries that entry: ``copy.storage.update_metadata({"dell_rl": ...})``).

``metadata.json`` is Minari 0.5's: ``dataset_id``, ``total_episodes``, ``total_steps``,
``data_format`` (``"hdf5"``), ``observation_space`` and ``action_space`` (Minari's JSON form of
gymnasium Box / Dict spaces; a Box keeps full ``low`` / ``high`` arrays, which Minari needs, in
its dtype and compact JSON: about 175 KB for a 7×64×64 BEV), ``jpeg_encoding`` (``false``: the
data are stored raw), ``minari_version`` (:data:`MINARI_VERSION`, the release whose format this
is and which the tests load it with; Minari refuses a dataset whose version it does not list as
supported), ``dataset_size`` (MB) and ``description``. Not written: ``env_spec`` /
``eval_env_spec`` (the registered envs ``dell/<Ability>-v0`` observe the whole contract, not the
``obs`` group the dataset keeps, so a recovered env would not match the dataset's observation
space), reference scores, author and code permalink. A storage without ``action`` or ``next/*``
keys gets Minari's required members anyway: NaN actions, zero rewards, no terminations, a
truncation at the last step; they are not read back.

Reading and writing need ``h5py`` only; ``pip install 'dell-rl[minari]'`` also installs
``minari`` (0.5.4 tested; it needs Python >= 3.11) to load the datasets with Minari itself.

Example (an episode of ``T = 3`` steps, written with h5py the way Minari does):
    >>> import tempfile, h5py, numpy as np
    >>> from dell_rl.data.keys import EGO_FEATURES
    >>> from dell_rl.data.minari_io import export_minari, import_minari
    >>> root = tempfile.mkdtemp()
    >>> T = 3
    >>> with h5py.File(root + "/main_data.hdf5", "w") as f:
    ...     ep = f.create_group("episode_0")
    ...     ep["observations/bev"] = np.zeros((T + 1, 7, 16, 16), np.float32)
    ...     ep["observations/objects"] = np.zeros((T + 1, 4, 10), np.float32)
    ...     ep["observations/ego"] = np.zeros((T + 1, len(EGO_FEATURES)), np.float32)
    ...     ep["actions"] = np.zeros((T, 2), np.float32)
    ...     ep["rewards"] = np.ones(T)
    ...     ep["terminations"] = np.array([False, False, True])
    ...     ep["truncations"] = np.zeros(T, bool)
    ...     ep["infos/expert/waypoints"] = np.zeros((T + 1, 10, 2), np.float32)
    ...     ep["infos/expert/target_speed"] = np.full(T + 1, 7.5)
    >>> st = import_minari(root, root + "/storage/Merge", "Merge")
    >>> len(st), st.episode_ids, st[:]["next", "done"].flatten().tolist()
    (3, [0], [False, False, True])
    >>> path = export_minari(st, root + "/minari", dataset_id="dell-merge-v0")
    >>> path.name, sorted(p.name for p in (path / "data").iterdir())
    ('dell-merge-v0', ['main_data.hdf5', 'metadata.json'])

With a storage on disk (``dell data export-minari`` / ``import-minari`` do the same):
    >>> export_minari("data/default/Merge", "minari_datasets")  # doctest: +SKIP
    PosixPath('minari_datasets/dell-merge-v0')
    >>> import_minari("logs/my-drives-v0", "data/mine/Merge", "Merge",
    ...               key_map={"obs/bev": "observations/camera_bev"})  # doctest: +SKIP

And read by Minari itself (``pip install 'dell-rl[minari]'``):
    >>> import os, minari  # doctest: +SKIP
    >>> os.environ["MINARI_DATASETS_PATH"] = "minari_datasets"  # doctest: +SKIP
    >>> episode = minari.load_dataset("dell-merge-v0")[0]  # doctest: +SKIP
    >>> episode.observations["bev"].shape, episode.actions.shape  # doctest: +SKIP
    ((207, 7, 64, 64), (206, 2))
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from dell_rl.data import keys
from dell_rl.data.storage import StorageError, TaskStorage, building, check_new_storage

__all__ = ["import_minari", "export_minari", "DEFAULT_KEY_MAP", "COLLECTOR_KEY_MAP", "REQUIRED", "MAIN_FILE",
           "METADATA_FILE", "MINARI_VERSION"]

MAIN_FILE = "main_data.hdf5"
METADATA_FILE = "metadata.json"
#: the Minari release whose dataset format the export writes (``metadata.json``'s ``minari_version``)
MINARI_VERSION = "0.5.4"
RECORD_ATTR = "dell_rl"  # metadata.json entry of an export: the key map, ability, contract version, meta
_RECORD_FORMAT = "dell-rl minari export"
_SEP = "/"
_COMPACT = (",", ":")  # JSON separators of the serialised spaces (a 7x64x64 BEV's bounds are 57k numbers)
_EPISODE = re.compile(r"episode_(\d+)$")
_DATASET_ID = re.compile(r"(?:[-\w][-\w/]*[-\w]/)?[-\w]+?-v\d+")  # Minari's DATASET_ID_RE, version required

#: contract key → path inside an episode group, read by :func:`import_minari`
DEFAULT_KEY_MAP: dict[str, str] = {
    "obs/bev": "observations/bev",
    "obs/objects": "observations/objects",
    "obs/ego": "observations/ego",
    "expert/waypoints": "infos/expert/waypoints",
    "expert/target_speed": "infos/expert/target_speed",
    "expert/action": "infos/expert/action",
    "aux/bev_semantic": "infos/aux/bev_semantic",
    "aux/boxes": "infos/aux/boxes",
    "aux/boxes_mask": "infos/aux/boxes_mask",
    "action": "actions",
    "next/reward": "rewards",
    "next/terminated": "terminations",
    "next/truncated": "truncations",
    keys.SOURCE: "infos/source",
    keys.ROUND: "infos/round",
    keys.STEP: "infos/step",
    keys.EPISODE: "infos/episode",
}
#: the key map of a dataset recorded by ``minari.DataCollector`` around a dell env: its
#: observation is the whole contract, so every obs/expert/aux key lies under ``observations/``
COLLECTOR_KEY_MAP: dict[str, str] = {
    k: "observations/" + k if k.split(_SEP)[0] in ("obs", "expert", "aux") else v for k, v in DEFAULT_KEY_MAP.items()
}
#: keys every episode must have (as in :mod:`dell_rl.data.npz_io`)
REQUIRED = ("obs/bev", "obs/objects", "obs/ego", "expert/waypoints", "expert/target_speed")
_STEP_KEYS = ("action", "next/reward", "next/terminated", "next/truncated")  # exactly T entries
_NEXT = {"next/reward": "rewards", "next/terminated": "terminations", "next/truncated": "truncations"}
_FILLED = (keys.TASK,)  # never read: from the ability
_META_KEPT_BY_CREATE = ("env_config", "config_hash", "target_frames")
_META_NOT_RESTORED = {"format", "contract_version", "package_version", "torchrl_version", "ability", "task",
                      "capacity", "frames", "episodes", "episode_ids", "episode_lengths", "seeds", "keys",
                      "created", "updated", *_META_KEPT_BY_CREATE}


def _h5py():
    try:
        import h5py
    except ImportError:
        raise ImportError(
            "reading and writing Minari datasets needs h5py, which is not installed: "
            "pip install 'dell-rl[minari]' (or pip install 'h5py>=3.10')"
        ) from None
    return h5py


# --- import ----------------------------------------------------------------------------------
def _main_file(src: Path) -> Path:
    """``main_data.hdf5`` of a dataset directory, its ``data/`` directory, or the file itself."""
    if src.is_file():
        return src
    for candidate in (src / "data" / MAIN_FILE, src / MAIN_FILE):
        if candidate.is_file():
            return candidate
    raise FileNotFoundError(
        f"no Minari dataset at {src}: expected {src / 'data' / MAIN_FILE}; pass the dataset directory, "
        f"its data/ directory or the .hdf5 file"
    )


def _members(group, prefix: str = "") -> list[str]:
    """``"observations/bev [4, 7, 8, 8] float32"`` for every dataset below ``group``."""
    h5py = _h5py()
    out = []
    for name, item in group.items():
        path = prefix + name
        if isinstance(item, h5py.Group):
            out += _members(item, path + _SEP)
        elif isinstance(item, h5py.Dataset):
            kind = "strings" if item.dtype.kind in "SOU" else str(item.dtype)
            out.append(f"{path} {list(item.shape)} {kind}")
    return out


def _json_rows(dataset) -> list | None:
    """The per-step dicts of an ``infos`` dataset of JSON strings (recent Minari), else None."""
    try:
        rows = [json.loads(s.decode() if isinstance(s, bytes) else s) for s in dataset[()]]
    except (TypeError, ValueError, UnicodeDecodeError):
        return None
    return rows if all(isinstance(r, dict) for r in rows) else None


def _lookup(group, hpath: str, cache: dict):
    """The array at ``hpath`` inside an episode group (an h5py dataset or a numpy array), or None."""
    h5py = _h5py()
    node = group
    parts = [p for p in hpath.split(_SEP) if p]
    for i, part in enumerate(parts):
        if isinstance(node, h5py.Dataset):
            if node.dtype.kind not in "SOU":
                return None
            if node.name not in cache:
                cache[node.name] = _json_rows(node)
            rows = cache[node.name]
            if rows is None:
                return None
            values = []
            for row in rows:
                for p in parts[i:]:
                    row = row.get(p) if isinstance(row, dict) else None
                if row is None:
                    return None
                values.append(row)
            try:
                return np.asarray(values)
            except ValueError:
                return None
        if part not in node:
            return None
        node = node[part]
    if isinstance(node, h5py.Dataset) and node.dtype.kind not in "SOU" and node.ndim >= 1:
        return node
    return None


@dataclass
class _Episode:
    """One episode group, checked: where each key's data is and how many steps it has."""

    name: str
    episode: int
    seed: int
    length: int
    sources: dict = field(default_factory=dict)  # contract key -> (hdf5 path, dataset or array)


def _record(minari_meta: dict, path: Path) -> dict | None:
    """The ``dell_rl`` entry of an export's ``metadata.json`` (None for any other dataset)."""
    record = minari_meta.get(RECORD_ATTR)
    if not isinstance(record, dict) or record.get("format") != _RECORD_FORMAT:
        return None
    if record.get("contract_version") != keys.CONTRACT_VERSION:
        raise StorageError(f"{path} was written under key contract v{record.get('contract_version')}, "
                           f"this is v{keys.CONTRACT_VERSION}")
    return record


def _key_map(key_map: Mapping | None, record: dict | None, base: dict[str, str]) -> dict[str, str]:
    """The key map of an import: the export's own (or ``base``), updated with ``key_map``."""
    mapping = dict(record["key_map"]) if record else dict(base)
    if not key_map:
        return mapping
    unknown = sorted(set(key_map) - set(DEFAULT_KEY_MAP) - set(mapping))
    if unknown:
        raise ValueError(f"key_map names unknown keys {unknown}; valid names: {', '.join(DEFAULT_KEY_MAP)}")
    for name, hpath in key_map.items():
        if hpath is None:
            if name in REQUIRED:
                raise ValueError(f"key_map cannot drop the required key {name!r} (required: {', '.join(REQUIRED)})")
            mapping.pop(name, None)
        elif not isinstance(hpath, str) or not hpath.strip(_SEP) or hpath.startswith(_SEP):
            raise ValueError(f"key_map[{name!r}] must be a path inside the episode group such as "
                             f"'observations/camera_bev', got {hpath!r}")
        else:
            mapping[name] = hpath
    return mapping


def _int_attr(value, default: int) -> int:
    if isinstance(value, (bool, np.bool_)):
        return default
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, np.ndarray) and value.size == 1 and value.dtype.kind in "iu":
        return int(value.item())
    return default  # absent, or "None" as Minari < 0.5 wrote a missing seed


def _check_episode(path: Path, name: str, group, mapping: dict[str, str], record: dict | None) -> _Episode:
    """Find every mapped key of one episode group and check the lengths (reads episode ids only)."""
    where = f"{path}: {name}"
    cache: dict = {}
    found = {k: (hp, _lookup(group, hp, cache)) for k, hp in mapping.items()}
    found = {k: v for k, v in found.items() if v[1] is not None}
    missing = [k for k in REQUIRED if k not in found]
    if missing:
        listing = "\n  ".join(_members(group)) or "(nothing)"
        raise StorageError(
            f"{where} lacks {', '.join(f'{k} (at {mapping.get(k)!r})' for k in missing)}; pass key_map "
            f"(--key-map '{{\"{missing[0]}\": \"<path in the episode group>\"}}') to read it from another path. "
            f"The episode holds:\n  {listing}"
        )
    steps = [(k, found[k]) for k in _STEP_KEYS if k in found]
    total = _int_attr(group.attrs.get("total_steps"), -1)
    if steps:
        length, by = steps[0][1][1].shape[0], f"'{steps[0][1][0]}'"
    elif total >= 0:
        length, by = total, "its total_steps attribute"
    else:
        raise StorageError(f"{where} has no actions, rewards, terminations or truncations and no total_steps "
                           f"attribute: the number of steps is unknown; add 'actions' or map 'action' with key_map")
    if length == 0:
        raise StorageError(f"{where} has no steps ({by} is empty); remove the episode")
    if total >= 0 and total != length:
        raise StorageError(f"{where}: total_steps attribute says {total} steps but {by} has {length}")
    for k, (hp, data) in found.items():
        n = data.shape[0]
        allowed = (length,) if k in _STEP_KEYS else (length, length + 1)
        if n not in allowed:
            expect = f"{length} (one per step)" + ("" if k in _STEP_KEYS else f" or {length + 1} (with the final one)")
            raise StorageError(f"{where}: '{hp}' ({k}) has {n} entries, expected {expect}: the episode has "
                               f"{length} steps (from {by}); fix the episode or map {k} to another path with key_map")
        have = tuple(data.shape[1:])
        if k in _NEXT and have in ((), (1,)):
            continue
        if why := keys.shape_error(k, have):
            raise StorageError(f"{where}: '{hp}': {why} (see dell_rl.data.keys); map {k} to the right path "
                               "with key_map")
    episode = int(_EPISODE.match(name).group(1))
    if keys.EPISODE in found:
        hp, data = found[keys.EPISODE]
        ids = np.unique(np.asarray(data[:length]))
        if len(ids) != 1 or ids.dtype.kind not in "iuf" or not np.isfinite(ids[0]) or ids[0] != np.round(ids[0]):
            raise StorageError(f"{where}: '{hp}' (episode) must hold the same integer episode id at every step, "
                               f"found {ids[:5].tolist()}; fix it or skip it with key_map {{\"episode\": null}}")
        episode = int(ids[0])
    elif record is not None:
        episode = _int_attr(group.attrs.get("dell_episode"), episode)  # exports of dell-rl before infos/episode
    return _Episode(name, episode, _int_attr(group.attrs.get("seed"), -1), length, found)


def _frames(ep: _Episode, ability: str, path: Path) -> TensorDict:
    """The episode's frames in the contract (reads the data)."""
    n = ep.length
    fields: dict[str, torch.Tensor] = {}
    for k, (hp, data) in ep.sources.items():
        a = np.asarray(data[:n])
        try:
            keys.check_frames(k, a)
        except ValueError as err:
            raise StorageError(f"{path}: {ep.name}: '{hp}': {err}") from None
        dtype = keys.STORED_DTYPES.get(k)
        if k in ("obs/bev", "expert/target_speed"):
            try:
                if k == "obs/bev":
                    a = keys.encode_bev(a)
                else:
                    keys.check_target_speed(a)
            except ValueError as err:
                raise StorageError(f"{path}: {ep.name}: '{hp}' ({k}): {err}") from None
        elif dtype is not None and np.dtype(dtype).kind in "iub" and a.dtype.kind == "f":
            if not np.all(np.isfinite(a)) or not np.array_equal(a, np.round(a)):
                raise StorageError(f"{path}: {ep.name}: '{hp}' ({k}) holds non-integer values; it must be "
                                   f"{np.dtype(dtype).name}")
        if dtype is not None:
            a = a.astype(dtype, copy=False)
        if k in _NEXT or k == "next/done":
            a = a.reshape(n, 1)
        fields[k] = torch.from_numpy(np.ascontiguousarray(a))
    if "next/done" not in fields and "next/terminated" in fields and "next/truncated" in fields:
        fields["next/done"] = fields["next/terminated"] | fields["next/truncated"]
    fields[keys.TASK] = torch.full((n,), keys.task_id(ability), dtype=torch.int64)
    fields[keys.EPISODE] = torch.full((n,), ep.episode, dtype=torch.int64)
    fields.setdefault(keys.STEP, torch.arange(n, dtype=torch.int64))
    fields.setdefault(keys.SOURCE, torch.zeros(n, dtype=torch.int64))
    return TensorDict(fields, batch_size=[n]).unflatten_keys(_SEP)


def _shape(shape: tuple | None) -> str:
    return "absent" if shape is None else str(list(shape))


def _schema(ep: _Episode) -> dict[str, tuple]:
    return {k: tuple(d.shape[1:]) for k, (_, d) in sorted(ep.sources.items())}


def _metadata(path: Path) -> dict:
    meta_path = path.parent / METADATA_FILE
    if not meta_path.is_file():
        return {}
    try:
        meta = json.loads(meta_path.read_text())
    except (ValueError, UnicodeDecodeError):
        return {}
    return meta if isinstance(meta, dict) else {}


def import_minari(src: str | os.PathLike, storage_dir: str | os.PathLike, ability: str, *,
                  key_map: Mapping[str, str | None] | None = None) -> TaskStorage:
    """A new task storage of ``ability`` from a Minari dataset (see the module doc for the layout).

    Args:
        src: the dataset directory, its ``data/`` directory or the ``main_data.hdf5`` file.
        storage_dir: the task storage to create (absent or an empty directory).
        ability: the ability the episodes show (stored under ``task``).
        key_map: contract key → path inside an episode group, overriding :data:`DEFAULT_KEY_MAP`
            (``None`` skips an optional key), e.g. ``{"obs/bev": "observations/camera_bev"}``.

    Raises:
        StorageError: not an HDF5 file, no episode groups, a required key missing, lengths or
            shapes that do not fit; nothing is written then.
        FileNotFoundError: no dataset at ``src``.
        ImportError: h5py is not installed.
    """
    keys.task_id(ability)
    h5py = _h5py()
    src = Path(src)
    path = _main_file(src)
    storage_dir = check_new_storage(storage_dir)
    if not h5py.is_hdf5(path):
        raise StorageError(f"{path} is not an HDF5 file; a Minari dataset keeps its episodes in "
                           f"data/{MAIN_FILE} (export one with `dell data export-minari`)")
    minari_meta = _metadata(path)
    record = _record(minari_meta, path)
    if record is not None and record.get("ability") != ability:
        raise StorageError(f"{path} was exported from a {record.get('ability')!r} task storage; "
                           f"import it with ability {record.get('ability')!r}, not {ability!r}")
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise StorageError(f"{path} is not a readable HDF5 file ({err})") from None
    with f:
        names = sorted((n for n in f if _EPISODE.match(n) and isinstance(f[n], h5py.Group)),
                       key=lambda n: int(_EPISODE.match(n).group(1)))
        if not names:
            raise StorageError(f"{path} holds no episode groups (episode_<id>); it is not a Minari dataset "
                               f"(top-level members: {sorted(f)[:10]})")
        recorded_env = isinstance(f[names[0]].get("observations/obs"), h5py.Group)  # DataCollector(dell env)
        mapping = _key_map(key_map, record, COLLECTOR_KEY_MAP if recorded_env else DEFAULT_KEY_MAP)
        episodes = [_check_episode(path, n, f[n], mapping, record) for n in names]
        first = _schema(episodes[0])
        for ep in episodes[1:]:
            schema = _schema(ep)
            if schema != first:
                diff = sorted(k for k in set(schema) | set(first) if schema.get(k) != first.get(k))
                shown = "; ".join(f"{k}: {_shape(schema.get(k))} vs {_shape(first.get(k))}" for k in diff)
                raise StorageError(
                    f"{path}: {ep.name} differs from {episodes[0].name} in the keys or per-step shapes of {diff} "
                    f"({shown}); every episode of a task storage needs the same keys and shapes"
                )
        ids = [ep.episode for ep in episodes]
        if len(set(ids)) != len(ids):
            raise StorageError(f"{path}: episode ids repeat ({sorted(ids)[:10]}...)")
        dell_meta = record.get("meta", {}) if record else {}
        dataset_id = minari_meta.get("dataset_id") or _text_attr(f.attrs.get("dataset_id"))
        total = sum(ep.length for ep in episodes)
        with building(storage_dir) as tmp:
            st = TaskStorage.create(tmp, ability, capacity=max(total, 1),
                                    target_frames=dell_meta.get("target_frames", total),
                                    env_config=dell_meta.get("env_config"), config_hash=dell_meta.get("config_hash"))
            for ep in episodes:
                st.append(_frames(ep, ability, path), [(ep.episode, ep.seed, ep.length)])
            restored = {k: v for k, v in dell_meta.items() if k not in _META_NOT_RESTORED}
            st.update_meta(**{"complete": True, **restored, "imported_from": str(src),
                              "minari_dataset_id": dataset_id})
            del st
    return TaskStorage.open(storage_dir)


def _text_attr(value) -> str | None:
    if isinstance(value, bytes):
        return value.decode()
    return value if isinstance(value, str) else None


# --- export ----------------------------------------------------------------------------------
def _placement(names: list[str]) -> dict[str, str]:
    """Stored key → path in an episode group (the key map the export records)."""
    out = {}
    for name in names:
        if name in _FILLED:
            continue
        if name.startswith("obs/"):
            out[name] = "observations/" + name[len("obs/"):]
        elif name == "action":
            out[name] = "actions"
        elif name in _NEXT:
            out[name] = _NEXT[name]
        else:
            out[name] = "infos/" + name
    return out


def _box(low, high, shape, dtype) -> dict:
    """Minari's JSON form of a gymnasium ``Box``: full ``low`` / ``high`` arrays in the Box's dtype.

    Minari 0.5.4 rebuilds a Box as ``Box(np.array(low, dtype), ...)`` and gymnasium (1.x) refuses a
    0-d ``low`` for a shaped Box, so scalar bounds would not load; integer dtypes keep the arrays
    short (``0`` rather than ``0.0``).
    """
    dtype = np.dtype(dtype)
    return {"type": "Box", "dtype": str(dtype), "shape": list(shape),
            "low": np.broadcast_to(np.asarray(low, dtype=dtype), shape).tolist(),
            "high": np.broadcast_to(np.asarray(high, dtype=dtype), shape).tolist()}


def _spaces(schema: dict) -> tuple[str, str]:
    obs = {}
    for name, spec in schema.items():
        if name.startswith("obs/"):
            low, high = (0, keys.BEV_SCALE) if name == "obs/bev" else (-math.inf, math.inf)
            obs[name[len("obs/"):]] = _box(low, high, spec["shape"], spec["dtype"])
    spec = schema.get("action", {"shape": [2], "dtype": "float32"})
    if spec["shape"] == [2]:
        low, high = (keys.ACCELERATION_RANGE[0], keys.STEERING_RANGE[0]), (keys.ACCELERATION_RANGE[1], keys.STEERING_RANGE[1])
    else:
        low, high = -math.inf, math.inf
    action = _box(low, high, spec["shape"], spec["dtype"])
    return json.dumps({"type": "Dict", "subspaces": obs}, separators=_COMPACT), json.dumps(action, separators=_COMPACT)


def export_minari(storage: str | os.PathLike | TaskStorage, out_dir: str | os.PathLike,
                  dataset_id: str | None = None) -> Path:
    """Write a task storage as the Minari dataset ``out_dir/<dataset_id>/`` and return its path.

    ``dataset_id`` defaults to ``dell-<ability>-v0`` (Minari ids end in ``-v<version>``; with
    ``/`` for namespaces). An existing dataset directory is refused. The dataset is written in a
    temporary directory and renamed into place, so it is complete or absent. See the module doc
    for what is and is not written.
    """
    h5py = _h5py()
    st = storage if isinstance(storage, TaskStorage) else TaskStorage.open(storage)
    dataset_id = dataset_id or f"dell-{st.ability.lower()}-v0"
    if not _DATASET_ID.fullmatch(dataset_id):
        raise ValueError(f"dataset id {dataset_id!r} is not a Minari id: use letters, digits, '_' and '-', "
                         f"'/' after a namespace, and end in -v<version>, e.g. 'dell-merge-v0' or 'dell/merge-v0'")
    if len(st) == 0:
        raise StorageError(f"{st.root} holds no frames; collect the task first")
    schema = st.meta["keys"]
    if not any(k.startswith("obs/") for k in schema):
        raise StorageError(f"{st.root} has no obs/* keys; a Minari dataset needs observations")
    final = Path(out_dir) / dataset_id
    if final.exists():
        raise StorageError(f"{final} already exists; delete it or choose another dataset id (--dataset-id)")
    placement = _placement(sorted(schema))
    frames = st[:]
    with building(final) as tmp:
        data = tmp / "data"
        data.mkdir()
        record = {"format": _RECORD_FORMAT, "contract_version": keys.CONTRACT_VERSION, "ability": st.ability,
                  "key_map": placement}
        spans = st.episode_spans()
        with h5py.File(data / MAIN_FILE, "w", track_order=True) as f:
            for i, ((_, start, end), seed) in enumerate(zip(spans, st.meta["seeds"], strict=True)):
                _write_episode(f.create_group(f"episode_{i}"), frames[start:end], placement, i, seed)
        observation_space, action_space = _spaces(schema)
        meta = {
            "dataset_id": dataset_id, "total_episodes": len(spans), "total_steps": len(st), "data_format": "hdf5",
            "jpeg_encoding": False, "observation_space": observation_space, "action_space": action_space,
            "minari_version": MINARI_VERSION, "dataset_size": round((data / MAIN_FILE).stat().st_size / 1e6, 1),
            "description": f"dell-rl task storage {st.ability} ({len(st)} frames, {len(spans)} episodes), "
                           f"key contract v{keys.CONTRACT_VERSION}",
            RECORD_ATTR: {**record, "meta": {k: v for k, v in st.meta.items()
                                             if k not in ("keys", "episode_ids", "episode_lengths", "seeds")}},
        }
        (data / METADATA_FILE).write_text(json.dumps(meta))
    return final


def _write_episode(g, ep: TensorDict, placement: dict[str, str], index: int, seed: int) -> None:
    n = ep.shape[0]
    g.attrs["id"] = index
    g.attrs["total_steps"] = n
    if seed >= 0:
        g.attrs["seed"] = seed
    flat = ep.flatten_keys(_SEP)
    for name, hpath in placement.items():
        a = flat.get(name).numpy()
        if name in _NEXT and a.ndim == 2 and a.shape[1] == 1:
            a = a[:, 0]
        if hpath.startswith(("observations/", "infos/")):
            a = np.concatenate([a, a[-1:]])  # Minari's T+1-th entry: the last frame again
        g.create_dataset(hpath, data=a)
    if "actions" not in g:
        g.create_dataset("actions", data=np.full((n, 2), np.nan, np.float32))
    if "rewards" not in g:
        g.create_dataset("rewards", data=np.zeros(n, np.float32))
    if "terminations" not in g:
        g.create_dataset("terminations", data=np.zeros(n, bool))
    if "truncations" not in g:
        g.create_dataset("truncations", data=np.arange(n) == n - 1)
