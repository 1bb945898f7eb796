"""Bad files into every data reader: truncated, empty, wrong dtype, wrong shape, NaN / inf.

Each case gets a clear error that names the file and nothing is written: an opened storage is
left byte for byte as it was, an import creates no storage (the README's table of faults)."""

import json

import h5py
import numpy as np
import pytest
from storage_frames import contract_storage

from dell_rl.data import keys, mcap_io
from dell_rl.data.mcap_io import export_mcap, import_mcap
from dell_rl.data.minari_io import MAIN_FILE, export_minari, import_minari
from dell_rl.data.npz_io import import_npz
from dell_rl.data.storage import META_FILE, STORAGE_DIR, StorageError, TaskStorage

FAULTS = ("truncated", "empty", "wrong dtype", "wrong shape", "nan")


def _snapshot(root):
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _cut(path, fault):
    raw = path.read_bytes()
    path.write_bytes(b"" if fault == "empty" else raw[: len(raw) // 2])


# --- a task storage: meta.json and the memmap files ---------------------------------------------
def _edit_json(path, **fields):
    path.write_text(json.dumps({**json.loads(path.read_text()), **fields}))


def _bad_meta(root, fault):
    meta = root / META_FILE
    if fault in ("truncated", "empty"):
        _cut(meta, fault)
    elif fault == "wrong dtype":
        _edit_json(meta, frames="15")
    elif fault == "wrong shape":
        _edit_json(meta, episode_lengths=[5, 4, 6, 1])
    else:
        meta.write_text(meta.read_text().replace('"capacity": 15', '"capacity": NaN'))
    return meta, {"truncated": "truncated or corrupted", "empty": r"truncated or corrupted \(empty\)",
                  "wrong dtype": "fields of the wrong type: frames='15'", "wrong shape": "inconsistent",
                  "nan": "holds NaN"}[fault]


def _bad_memmap(root, fault):
    ego = root / STORAGE_DIR / "obs" / "ego.memmap"
    record = root / STORAGE_DIR / "obs" / "meta.json"
    if fault in ("truncated", "empty"):
        _cut(ego, fault)
        return ego, rf"is truncated \(\d+ of {15 * len(keys.EGO_FEATURES) * 4} bytes\)"
    if fault in ("wrong dtype", "wrong shape"):  # the file's own record disagrees with meta.json
        spec = json.loads(record.read_text())["ego"]
        spec.update(dtype="torch.float16") if fault == "wrong dtype" else spec.update(shape=[15, 6])
        _edit_json(record, ego=spec)
        return root / STORAGE_DIR, r"disagree with .*meta\.json \(obs/ego: stored .*listed"
    data = np.memmap(ego, dtype=np.float32, mode="r+", shape=(15, len(keys.EGO_FEATURES)))
    data[7, 3] = np.inf
    data.flush()
    return ego, r"holds NaN or inf values \(first at row 7\)"


@pytest.mark.parametrize("fault", FAULTS)
@pytest.mark.parametrize("part", ["meta.json", "memmap"])
def test_a_bad_task_storage_is_named_and_left_as_it_was(part, fault, tmp_path):
    root = tmp_path / "Merge"
    contract_storage(root)
    named, match = (_bad_meta if part == "meta.json" else _bad_memmap)(root, fault)
    before = _snapshot(root)
    with pytest.raises(StorageError, match=rf"{named}.*{match}.*(collect|again)"):
        TaskStorage.open(root)
    assert _snapshot(root) == before


# --- the import formats -------------------------------------------------------------------------
def _bad_frames(frames, fault):
    """A (time-first) dict of arrays with the fault of ``fault`` in obs/ego or expert/waypoints."""
    frames = dict(frames)
    if fault == "wrong dtype":
        frames["obs/ego"] = np.full(frames["obs/ego"].shape, "x")
    elif fault == "wrong shape":
        frames["expert/waypoints"] = frames["expert/waypoints"][:, :9]
    else:
        frames["obs/ego"] = frames["obs/ego"].copy()
        frames["obs/ego"][len(frames["obs/ego"]) // 2, 0] = np.nan
    return frames


_FRAME_FAULTS = {"wrong dtype": r"obs/ego holds <U1 values; it must be numeric \(stored as float32\)",
                 "wrong shape": r"expert/waypoints has per-frame shape \[9, 2\], the contract needs \[10, 2\]",
                 "nan": r"obs/ego holds NaN or inf \(first at step \d+\)"}


def _npz_input(src, tmp_path, fault):
    d = tmp_path / "npz"
    d.mkdir()
    frames = {k: v.numpy() for k, v in src[0:5].flatten_keys("/").items()
              if k in ("obs/bev", "obs/objects", "obs/ego", "expert/waypoints", "expert/target_speed")}
    path = d / "episode_0.npz"
    np.savez(path, **(frames if fault in ("truncated", "empty") else _bad_frames(frames, fault)))
    if fault in ("truncated", "empty"):
        _cut(path, fault)
    match = {"truncated": "truncated or not an .npz file", "empty": "is empty"}.get(fault, _FRAME_FAULTS.get(fault))
    return path, match, lambda dest: import_npz(d, dest, "Merge")


def _mcap_input(src, tmp_path, fault, monkeypatch):
    if fault not in ("truncated", "empty"):
        frame = mcap_io._frame_bytes
        monkeypatch.setattr(mcap_io, "_frame_bytes", lambda row: frame(
            {k: v[0] for k, v in _bad_frames({k: v[None] for k, v in row.items()}, fault).items()}))
    (path,) = export_mcap(src.root, tmp_path / "mcap", per="task")
    monkeypatch.undo()
    if fault in ("truncated", "empty"):
        _cut(path, fault)
    match = {"truncated": "not a readable dell-rl MCAP log", "empty": "is empty"}.get(fault, _FRAME_FAULTS.get(fault))
    return path, match, lambda dest: import_mcap(path, dest)


def _minari_input(src, tmp_path, fault):
    path = export_minari(src, tmp_path / "minari", dataset_id="bad-v0") / "data" / MAIN_FILE
    if fault in ("truncated", "empty"):
        _cut(path, fault)
    else:
        with h5py.File(path, "r+") as f:
            ep = f["episode_1"]
            frames = {"obs/ego": ep["observations/ego"][()], "expert/waypoints": ep["infos/expert/waypoints"][()]}
            bad = _bad_frames(frames, fault)
            del ep["observations/ego"], ep["infos/expert/waypoints"]
            ep["observations/ego"] = bad["obs/ego"].astype("S1") if fault == "wrong dtype" else bad["obs/ego"]
            ep["infos/expert/waypoints"] = bad["expert/waypoints"]
    match = {"truncated": "not a readable HDF5 file|not an HDF5 file", "empty": "not an HDF5 file",
             "wrong dtype": r"episode_1 lacks obs/ego", "wrong shape": r"episode_1: 'infos/expert/waypoints': "
             + _FRAME_FAULTS["wrong shape"], "nan": r"episode_1: 'observations/ego': " + _FRAME_FAULTS["nan"]}[fault]
    return path, match, lambda dest: import_minari(path.parent.parent, dest, "Merge")


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    return contract_storage(tmp_path_factory.mktemp("src") / "Merge")


@pytest.mark.parametrize("fault", FAULTS)
@pytest.mark.parametrize("reader", ["npz", "mcap", "minari"])
def test_a_bad_import_file_is_named_and_nothing_is_written(reader, fault, source, tmp_path, monkeypatch):
    if reader == "npz":
        path, match, read = _npz_input(source, tmp_path, fault)
    elif reader == "mcap":
        path, match, read = _mcap_input(source, tmp_path, fault, monkeypatch)
    else:
        path, match, read = _minari_input(source, tmp_path, fault)
    dest = tmp_path / "out" / "Merge"
    with pytest.raises(StorageError, match=rf"{path}.*({match})"):
        read(dest)
    assert not dest.exists() and (not dest.parent.exists() or not any(dest.parent.iterdir()))


def test_a_listed_key_of_an_unknown_dtype_is_named(tmp_path):
    root = tmp_path / "Merge"
    contract_storage(root)
    meta = json.loads((root / META_FILE).read_text())
    meta["keys"]["obs/ego"]["dtype"] = "float99"
    (root / META_FILE).write_text(json.dumps(meta))
    with pytest.raises(StorageError, match=r"meta\.json lists key obs/ego as .*float99.*not a dtype and a shape"):
        TaskStorage.open(root)
