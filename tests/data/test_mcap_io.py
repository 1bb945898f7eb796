"""Task storage ⇄ MCAP: exact round trip on a real collected storage, Foxglove channels, errors."""

import json

import pytest
from mcap.reader import make_reader
from storage_frames import assert_identical

from dell_rl.collectors import collect_task
from dell_rl.data import keys
from dell_rl.data.mcap_io import FRAME_TOPIC, export_mcap, import_mcap
from dell_rl.data.storage import StorageError, TaskStorage

SMALL = {"observation": {"bev_size": 32, "max_objects": 8}}


@pytest.fixture(scope="module")
def storage(tmp_path_factory):
    root = tmp_path_factory.mktemp("collected")
    return collect_task("TSign", 120, root, workers=1, seed=0, progress=False, env_config=SMALL)


class TestRoundTrip:
    @pytest.mark.parametrize("per", ["episode", "task"])
    def test_storage_mcap_storage_is_identical(self, storage, tmp_path, per):
        files = export_mcap(storage.root, tmp_path / "mcap", per=per)
        assert len(files) == (storage.meta["episodes"] if per == "episode" else 1)
        back = import_mcap(tmp_path / "mcap", tmp_path / "back" / "TSign")
        assert_identical(storage, back)
        assert_identical(storage, TaskStorage.open(tmp_path / "back" / "TSign"))

    def test_foxglove_channels(self, storage, tmp_path):
        (path,) = export_mcap(storage.root, tmp_path, per="task")
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
            counts = {summary.channels[k].topic: v for k, v in summary.statistics.channel_message_counts.items()}
            _, _, msg = next(reader.iter_messages(topics=["/objects"]))
        assert schemas["/objects"] == "foxglove.SceneUpdate"
        assert schemas["/expert/plan"] == "foxglove.PosesInFrame"
        assert counts[FRAME_TOPIC] == counts["/ego"] == counts["/expert/plan"] == len(storage)
        scene = json.loads(msg.data)
        assert scene["entities"][0]["frame_id"] == "ego"
        n_boxes = int(storage[0][keys.AUX_BOXES_MASK].sum())
        assert len(scene["entities"][0]["cubes"]) == n_boxes


class TestErrors:
    def test_not_an_mcap_file(self, tmp_path):
        bad = tmp_path / "x.mcap"
        bad.write_bytes(b"not an mcap file")
        with pytest.raises(StorageError, match="not a readable dell-rl MCAP"):
            import_mcap(bad, tmp_path / "out" / "TSign")

    def test_missing_source(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="no .mcap file"):
            import_mcap(tmp_path / "nothing", tmp_path / "out" / "TSign")

    def test_bad_per(self, storage, tmp_path):
        with pytest.raises(ValueError, match="per must be"):
            export_mcap(storage.root, tmp_path, per="frame")
