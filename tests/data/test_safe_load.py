"""Opening a file runs no code: torch.save files, NPZ episodes, MCAP frames, task storages."""

import json
import pickle
import shutil
from collections import OrderedDict

import numpy as np
import pytest
import torch
from crafted_files import WritesAFile, npz_bytes
from storage_frames import contract_storage
from tensordict import NonTensorData, TensorDict

from dell_rl.data import keys, mcap_io
from dell_rl.data.mcap_io import export_mcap, import_mcap
from dell_rl.data.npz_io import export_npz, import_npz
from dell_rl.data.safe_load import UnreadableFileError, UnsafeFileError, check_plain, load_tensors
from dell_rl.data.storage import STORAGE_DIR, StorageError, TaskStorage


@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_a_bare_pickle_is_refused_and_runs_nothing(protocol, tmp_path):
    path, marker = tmp_path / "state.pt", tmp_path / "pwned"
    path.write_bytes(pickle.dumps({"w": WritesAFile(marker)}, protocol=protocol))
    with pytest.raises((UnsafeFileError, UnreadableFileError), match=str(path)):
        load_tensors(path)
    assert not marker.exists()


def test_torch_save_files(tmp_path):
    path, marker = tmp_path / "state.pt", tmp_path / "pwned"
    torch.save({"w": torch.ones(2), "rng": torch.get_rng_state(), "cfg": {"lr": 0.1, "sizes": (1, 2)}}, path)
    assert load_tensors(path)["cfg"] == {"lr": 0.1, "sizes": (1, 2)}
    torch.save({"w": WritesAFile(marker)}, path)
    with pytest.raises(UnsafeFileError, match=r"\(posix.system\); reading it could run code") as err:
        load_tensors(path)
    assert err.value.names == ["posix.system"] and not marker.exists()
    torch.save({"a": np.zeros(2)}, path)
    with pytest.raises(UnsafeFileError, match="numpy"):
        load_tensors(path)


def test_check_plain_keeps_module_state_dicts():
    sd = torch.nn.Linear(2, 2).state_dict()
    out = check_plain({"model": sd, "n": np.int64(3), "ok": np.bool_(True)})
    assert type(out["model"]) is OrderedDict and out["model"]._metadata == sd._metadata
    assert type(out["n"]) is int and out["ok"] is True
    with pytest.raises(TypeError, match="a has a key of type tuple"):
        check_plain({"a": {(1, 2): 0}})


def test_an_npz_episode_with_pickled_arrays_is_refused(tmp_path):
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "ep0.npz").write_bytes(npz_bytes(tmp_path / "pwned", **{"obs/ego": np.zeros((3, len(keys.EGO_FEATURES)))}))
    with pytest.raises(StorageError, match=r"ep0\.npz holds pickled \(object\) arrays; reading them could run code"):
        import_npz(tmp_path / "in", tmp_path / "st" / "Merge", "Merge")
    assert not (tmp_path / "pwned").exists() and not (tmp_path / "st").exists()


def test_an_mcap_frame_with_pickled_arrays_is_refused(tmp_path, monkeypatch):
    contract_storage(tmp_path / "src" / "Merge", ids_lengths=((0, 3),))
    frame = mcap_io._frame_bytes
    monkeypatch.setattr(mcap_io, "_frame_bytes", lambda row: npz_bytes(tmp_path / "pwned", **row))
    (path,) = export_mcap(tmp_path / "src" / "Merge", tmp_path / "mcap", per="task")
    monkeypatch.setattr(mcap_io, "_frame_bytes", frame)
    with pytest.raises(StorageError, match=rf"{path}: /dell/frame message 0 holds pickled \(object\) arrays"):
        import_mcap(path, tmp_path / "st" / "Merge")
    assert not (tmp_path / "pwned").exists() and not (tmp_path / "st").exists()


def test_a_storage_with_a_pickled_field_is_refused(tmp_path):
    """torchrl's memmap loader unpickles a non-tensor field: the storage is refused before it."""
    root, marker = tmp_path / "Merge", tmp_path / "pwned"
    contract_storage(root, ids_lengths=((0, 3),))
    crafted = TensorDict({"note": NonTensorData(WritesAFile(marker), batch_size=[3])}, [3])
    crafted.memmap(tmp_path / "crafted")
    shutil.copytree(tmp_path / "crafted" / "note", root / STORAGE_DIR / "note")
    record = root / STORAGE_DIR / "meta.json"
    record.write_text(json.dumps({**json.loads(record.read_text()), "note": {"type": "NonTensorData"}}))
    with pytest.raises(StorageError, match=r"note/other\.pickle is not part of a dell-rl task storage.*run code"):
        TaskStorage.open(root)
    assert not marker.exists()


def test_a_record_write_cut_short_by_a_kill_is_ignored_and_anything_else_refused(tmp_path):
    """atomic_write's temporary of meta.json / storage_metadata.json survives a SIGKILL; it is
    never read, so the storage still opens (a resume after the kill); another stray file is not."""
    root = tmp_path / "Merge"
    contract_storage(root, ids_lengths=((0, 3),))
    (root / STORAGE_DIR / ".storage_metadata.json.k1ll3d.tmp").write_text("{")
    (root / STORAGE_DIR / "obs" / ".meta.json.k1ll3d.tmp").write_text("")
    assert len(TaskStorage.open(root)) == 3
    (root / STORAGE_DIR / "obs" / "meta.json.tmp").write_text("")
    with pytest.raises(StorageError, match=r"obs/meta\.json\.tmp is not part of a dell-rl task storage"):
        TaskStorage.open(root)


def test_npz_export_import_still_round_trips(tmp_path):
    st = contract_storage(tmp_path / "src" / "Merge")
    export_npz(st.root, tmp_path / "npz")
    back = import_npz(tmp_path / "npz", tmp_path / "st" / "Merge", "Merge")
    assert torch.equal(back[:]["obs", "ego"], st[:]["obs", "ego"])
