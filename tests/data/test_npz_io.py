"""Plain NPZ episode layout → task storage: a real collected storage round trip and bad input."""

import numpy as np
import pytest
import torch

from dell_rl.collectors import collect_task
from dell_rl.data import keys
from dell_rl.data.npz_io import export_npz, import_npz
from dell_rl.data.storage import StorageError

SMALL = {"observation": {"bev_size": 32, "max_objects": 8}}


@pytest.fixture(scope="module")
def storage(tmp_path_factory):
    return collect_task("Overtake", 100, tmp_path_factory.mktemp("c"), workers=1, progress=False, env_config=SMALL)


def test_round_trip_keeps_contract_keys(storage, tmp_path):
    files = export_npz(storage.root, tmp_path / "npz")
    assert len(files) == storage.meta["episodes"]
    back = import_npz(tmp_path / "npz", tmp_path / "st" / "Overtake", "Overtake")
    a, b = storage[:], back[:]
    assert len(back) == len(storage) and back.meta["episode_lengths"] == storage.meta["episode_lengths"]
    for key in (keys.OBS_BEV, keys.OBS_OBJECTS, keys.OBS_EGO, keys.EXPERT_WAYPOINTS, keys.EXPERT_TARGET_SPEED,
                keys.EXPERT_ACTION, keys.AUX_BEV_SEMANTIC, keys.AUX_BOXES, keys.AUX_BOXES_MASK, keys.ACTION,
                keys.STEP):
        assert b.get(key).dtype == a.get(key).dtype, key
        assert torch.equal(b.get(key), a.get(key)), key
    assert (b.get(keys.TASK) == keys.task_id("Overtake")).all()


def _episode(path, t=4, **override):
    arrays = {"obs/bev": np.zeros((t, 7, 8, 8), np.float32), "obs/objects": np.zeros((t, 4, 10), np.float32),
              "obs/ego": np.zeros((t, len(keys.EGO_FEATURES)), np.float32), "expert/waypoints": np.zeros((t, 10, 2), np.float32),
              "expert/target_speed": np.zeros(t, np.float32)}
    arrays.update(override)
    arrays = {k: v for k, v in arrays.items() if v is not None}
    np.savez(path, **arrays)


def test_a_float_raster_in_0_1_is_stored_as_the_contract_uint8(tmp_path):
    bev = np.zeros((4, 7, 8, 8), np.float32)
    bev[:, 0] = 1.0
    bev[:, 5] = 0.5
    _episode(tmp_path / "a.npz", **{"obs/bev": bev})
    st = import_npz(tmp_path, tmp_path / "st" / "Merge", "Merge")
    stored = st[:][keys.OBS_BEV]
    assert stored.dtype == torch.uint8
    assert int(stored[:, 0].min()) == keys.BEV_SCALE and int(stored[:, 5].max()) == 128 and int(stored[:, 1].max()) == 0


class TestBadInput:
    def test_a_float_raster_outside_0_1_names_the_file_and_the_scale(self, tmp_path):
        _episode(tmp_path / "a.npz", **{"obs/bev": np.full((4, 7, 8, 8), 3.0, np.float32)})
        with pytest.raises(StorageError, match=r"a\.npz: a float obs/bev must lie in \[0, 1\].*round\(255"):
            import_npz(tmp_path, tmp_path / "st" / "Merge", "Merge")
        assert not (tmp_path / "st" / "Merge").exists()


    def test_class_index_target_speed_of_contract_v2_is_refused(self, tmp_path):
        _episode(tmp_path / "a.npz", **{"expert/target_speed": np.full(4, 3, np.int64)})
        with pytest.raises(StorageError, match=r"a\.npz: expert/target_speed is int64; "
                                               r"since key contract v3 it holds the expert's target speed in m/s"):
            import_npz(tmp_path, tmp_path / "st" / "Merge", "Merge")
        assert not (tmp_path / "st" / "Merge").exists()

    def test_unknown_and_missing_arrays(self, tmp_path):
        _episode(tmp_path / "a.npz", **{"obs/lidar": np.zeros((4, 3)), "obs/ego": None})
        with pytest.raises(StorageError, match=r"unknown arrays \['obs/lidar'\].*missing \['obs/ego'\].*valid names"):
            import_npz(tmp_path, tmp_path / "st" / "Merge", "Merge")

    def test_lengths_and_shapes_must_agree(self, tmp_path):
        _episode(tmp_path / "a.npz", **{"obs/ego": np.zeros((3, len(keys.EGO_FEATURES)), np.float32)})
        with pytest.raises(StorageError, match="first .time. dimension"):
            import_npz(tmp_path, tmp_path / "st" / "Merge", "Merge")
        (tmp_path / "a.npz").unlink()
        _episode(tmp_path / "a.npz")
        _episode(tmp_path / "b.npz", **{"obs/bev": np.zeros((4, 7, 16, 16), np.float32)})
        with pytest.raises(StorageError, match="differ from the first file"):
            import_npz(tmp_path, tmp_path / "st" / "Merge", "Merge")

    def test_no_files_and_unknown_ability(self, tmp_path):
        with pytest.raises(FileNotFoundError):
            import_npz(tmp_path, tmp_path / "st" / "Merge", "Merge")
        _episode(tmp_path / "a.npz")
        with pytest.raises(ValueError, match="unknown ability"):
            import_npz(tmp_path, tmp_path / "st" / "Flying", "Flying")
