"""Task storages: round trip, meta.json, the commit protocol and the errors on bad input."""

import json

import numpy as np
import pytest
import torch
from storage_frames import episodes
from torchrl.data import LazyMemmapStorage

from dell_rl.data import keys
from dell_rl.data.atomic import write_json_atomic
from dell_rl.data.provenance import dist_version
from dell_rl.data.storage import META_FILE, STORAGE_DIR, StorageError, TaskStorage


@pytest.fixture
def stored(tmp_path):
    root = tmp_path / "Merge"
    st = TaskStorage.create(root, "Merge", capacity=200, env_config={"a": 1}, config_hash="abc",
                            target_frames=150)
    frames, eps = episodes([(0, 30), (1, 40)])
    st.append(frames, eps)
    frames2, eps2 = episodes([(2, 25)])
    st.append(frames2, eps2)
    return root, torch.cat([frames, frames2])


class TestRoundTrip:
    def test_values_keys_dtypes(self, stored):
        root, frames = stored
        st = TaskStorage.open(root)
        assert len(st) == 95
        got = st[:]
        assert set(got.keys(True, True)) == set(frames.keys(True, True))
        for key in frames.keys(True, True):
            assert got[key].dtype == frames[key].dtype, key
            torch.testing.assert_close(got[key], frames[key], rtol=0, atol=0)

    def test_replay_buffer_samples_committed_frames(self, stored):
        root, _ = stored
        rb = TaskStorage.open(root).replay_buffer(batch_size=64)
        batch = rb.sample()
        assert batch.shape == (64,) and int(batch[keys.EPISODE].max()) <= 2

    def test_copy_to_a_larger_storage(self, stored, tmp_path):
        root, frames = stored
        st = TaskStorage.open(root)
        st.update_meta(next_route=7, rounds=[{"round": 0, "frames_before": 0, "first_route": 0}])
        copy = st.copy_to(tmp_path / "copy" / "Merge", capacity=500)
        assert copy.meta["capacity"] == 500 and copy.meta["copied_from"] == str(root)
        for k in ("episode_ids", "episode_lengths", "seeds", "next_route", "rounds", "config_hash",
                  "env_config", "target_frames", "keys"):
            assert copy.meta[k] == st.meta[k], k
        assert (copy[:] == frames).all()
        extra, eps = episodes([(9, 20)])
        copy.append(extra, eps)  # the room is there; the original is untouched
        assert len(TaskStorage.open(copy.root)) == 115 and len(TaskStorage.open(root)) == 95
        with pytest.raises(StorageError, match="already exists"):
            st.copy_to(copy.root)
        assert not list((tmp_path / "copy").glob(".*"))  # no temporary directory left

    def test_append_after_reopen(self, stored):
        root, _ = stored
        st = TaskStorage.open(root)
        frames, eps = episodes([(7, 5)])
        st.append(frames, eps)
        st = TaskStorage.open(root)
        assert st.episode_ids == [0, 1, 2, 7] and st.meta["next_route"] == 8
        assert st[:][keys.EPISODE][-5:].tolist() == [7] * 5


class TestTorchrlRecord:
    """torchrl's own ``storage_metadata.json``, which every commit rewrites with meta.json."""

    def test_it_is_what_torchrl_dumps(self, stored, tmp_path):
        root, frames = stored
        theirs = LazyMemmapStorage(200, scratch_dir=tmp_path / "scratch")
        theirs.set(torch.arange(len(frames)), frames)
        theirs.dumps(tmp_path / "dump")
        record = "storage_metadata.json"
        assert json.loads((root / STORAGE_DIR / record).read_text()) == json.loads((tmp_path / "dump" / record).read_text())

    def test_keep_rounds_rewinds_it_with_the_commit(self, stored):
        root, frames = stored
        st = TaskStorage.open(root)
        st.update_meta(rounds=[{"frames_before": 0, "first_route": 0}, {"frames_before": 70, "first_route": 2}])
        st.keep_rounds(1)
        assert json.loads((root / STORAGE_DIR / "storage_metadata.json").read_text())["len"] == 70
        loaded = LazyMemmapStorage(200, scratch_dir=root / STORAGE_DIR, existsok=True)
        loaded.loads(root / STORAGE_DIR)
        assert len(loaded) == 70
        st = TaskStorage.open(root)
        assert len(st) == 70 and st.episode_ids == [0, 1] and st.meta["next_route"] == 2
        assert torch.equal(st[:]["obs", "ego"], frames[:70]["obs", "ego"])


class TestMeta:
    def test_contents(self, stored):
        root, _ = stored
        meta = json.loads((root / META_FILE).read_text())
        assert meta["ability"] == "Merge" and meta["task"] == keys.task_id("Merge")
        assert meta["contract_version"] == keys.CONTRACT_VERSION
        assert meta["frames"] == 95 and meta["episodes"] == 3
        assert meta["episode_ids"] == [0, 1, 2] and meta["episode_lengths"] == [30, 40, 25]
        assert meta["seeds"] == [1000, 1001, 1002]
        assert meta["config_hash"] == "abc" and meta["env_config"] == {"a": 1}
        assert meta["capacity"] == 200 and meta["target_frames"] == 150
        assert meta["keys"]["obs/bev"] == {"shape": [3, 8, 8], "dtype": "float32"}
        assert meta["keys"]["expert/target_speed"] == {"shape": [], "dtype": "float32"}
        assert meta["package_version"] == dist_version("dell-rl") and meta["torchrl_version"] == dist_version("torchrl")

    def test_no_temp_files_left(self, stored):
        root, _ = stored
        assert not [p for p in root.rglob("*.tmp")]

    def test_uncommitted_rows_are_ignored(self, stored):
        """Rows written past the last commit (a kill before meta.json) are not part of it."""
        root, _ = stored
        st = TaskStorage.open(root)
        frames, _ = episodes([(9, 10)])
        st.storage.set(torch.arange(95, 105), frames)  # rows written, never committed
        st = TaskStorage.open(root)
        assert len(st) == 95 and st.episode_ids == [0, 1, 2]
        assert len(st.replay_buffer().storage) == 95


class TestAppendErrors:
    def test_duplicate_episode(self, stored):
        root, _ = stored
        frames, eps = episodes([(1, 5)])
        with pytest.raises(ValueError, match="already in"):
            TaskStorage.open(root).append(frames, eps)

    def test_capacity(self, stored):
        root, _ = stored
        frames, eps = episodes([(5, 120)])
        with pytest.raises(StorageError, match="room for 200"):
            TaskStorage.open(root).append(frames, eps)

    def test_key_mismatch(self, stored):
        root, _ = stored
        frames, eps = episodes([(5, 4)])
        with pytest.raises(ValueError, match="obs/ego"):
            TaskStorage.open(root).append(frames.exclude(("obs", "ego")), eps)

    def test_create_refuses_existing(self, stored):
        root, _ = stored
        with pytest.raises(StorageError, match="already holds"):
            TaskStorage.create(root, "Merge", capacity=10)


class TestOpenErrors:
    def test_missing(self, tmp_path):
        with pytest.raises(StorageError, match="no task storage"):
            TaskStorage.open(tmp_path / "nothing")
        with pytest.raises(StorageError, match="meta.json is missing"):
            TaskStorage.open(tmp_path)

    def test_truncated_meta(self, stored):
        root, _ = stored
        text = (root / META_FILE).read_text()
        (root / META_FILE).write_text(text[: len(text) // 2])
        with pytest.raises(StorageError, match=r"meta\.json is truncated or corrupted.*collect the task again"):
            TaskStorage.open(root)

    def test_other_contract_version(self, stored):
        root, _ = stored
        meta = json.loads((root / META_FILE).read_text())
        meta["contract_version"] = keys.CONTRACT_VERSION + 1
        write_json_atomic(root / META_FILE, meta)
        with pytest.raises(StorageError, match=f"key-contract version {keys.CONTRACT_VERSION + 1}.*collect the task again"):
            TaskStorage.open(root)

    def test_inconsistent_meta(self, stored):
        root, _ = stored
        meta = json.loads((root / META_FILE).read_text())
        meta["frames"] = 96
        write_json_atomic(root / META_FILE, meta)
        with pytest.raises(StorageError, match="inconsistent"):
            TaskStorage.open(root)

    def test_truncated_memmap(self, stored):
        root, _ = stored
        path = root / STORAGE_DIR / "obs" / "bev.memmap"
        with open(path, "r+b") as f:
            f.truncate(100)
        with pytest.raises(StorageError, match=r"bev\.memmap is truncated"):
            TaskStorage.open(root)

    def test_missing_memmap(self, stored):
        root, _ = stored
        (root / STORAGE_DIR / "step.memmap").unlink()
        with pytest.raises(StorageError, match=r"step\.memmap is missing"):
            TaskStorage.open(root)

    def test_rows_disagree_with_meta(self, stored):
        root, _ = stored
        path = root / STORAGE_DIR / "episode.memmap"
        ids = np.memmap(path, dtype=np.int64, mode="r+")
        ids[40] = 5
        ids.flush()
        del ids
        with pytest.raises(StorageError, match="disagree"):
            TaskStorage.open(root)

    def test_repairs_torchrl_record(self, stored):
        root, _ = stored
        (root / STORAGE_DIR / "storage_metadata.json").write_text('{"len": 9')
        assert len(TaskStorage.open(root)) == 95
