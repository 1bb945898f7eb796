"""Task storage ⇄ MCAP: exact round trip on a real collected storage, the Foxglove channels decoded
with the official protobuf decoder (mcap-protobuf-support) and checked against the storage, errors."""

import io
import json
import math

import numpy as np
import pytest
import torch
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from storage_frames import assert_identical
from tensordict import TensorDict

from dell_rl.collectors import collect_task
from dell_rl.data import keys
from dell_rl.data.mcap_io import FRAME_TOPIC, export_mcap, import_mcap
from dell_rl.data.storage import StorageError, TaskStorage

SMALL = {"observation": {"bev_size": 32, "max_objects": 8}}
FOXGLOVE = {"/objects": "foxglove.SceneUpdate", "/expert/plan": "foxglove.PosesInFrame",
            "/model/plan": "foxglove.PosesInFrame"}


@pytest.fixture(scope="module")
def storage(tmp_path_factory):
    root = tmp_path_factory.mktemp("collected")
    return collect_task("TSign", 120, root, workers=1, seed=0, progress=False, env_config=SMALL)


def decode_all(path) -> dict[str, list]:
    """Every message of an MCAP file, decoded, by topic in log-time order: protobuf with the official
    decoder (from the schema records in the file alone), JSON and the npz frames by hand."""
    factory = DecoderFactory()
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        counts = {summary.channels[k].topic: n for k, n in summary.statistics.channel_message_counts.items()}
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            if channel.message_encoding == "protobuf":
                assert schema.encoding == "protobuf" and schema.name == FOXGLOVE[channel.topic], channel.topic
                msg = factory.decoder_for(channel.message_encoding, schema)(message.data)
                assert msg.DESCRIPTOR.full_name == schema.name
            elif channel.message_encoding == "json":
                assert schema.encoding == "jsonschema"
                msg = json.loads(message.data)
                assert set(msg) == set(json.loads(schema.data)["properties"]), channel.topic
            else:
                assert (channel.topic, channel.message_encoding) == (FRAME_TOPIC, "dell-npz")
                with np.load(io.BytesIO(message.data)) as z:
                    msg = {k: z[k] for k in z.files}
            out.setdefault(channel.topic, []).append((message.log_time, msg))
    assert {t: len(v) for t, v in out.items()} == {t: n for t, n in counts.items() if n}
    return out


def yaw_of(q) -> float:
    assert q.x == 0.0 and q.y == 0.0
    return 2.0 * math.atan2(q.z, q.w)


def check_plan(msg, waypoints: np.ndarray, t: int) -> None:
    assert msg.frame_id == "ego" and msg.timestamp.ToNanoseconds() == t
    assert [(p.position.x, p.position.y, p.position.z) for p in msg.poses] == [(float(x), float(y), 0.0)
                                                                               for x, y in waypoints]
    assert all(yaw_of(p.orientation) == 0.0 for p in msg.poses)


class TestRoundTrip:
    @pytest.mark.parametrize("per", ["episode", "task"])
    def test_storage_mcap_storage_is_identical(self, storage, tmp_path, per):
        files = export_mcap(storage.root, tmp_path / "mcap", per=per)
        assert len(files) == (storage.meta["episodes"] if per == "episode" else 1)
        back = import_mcap(tmp_path / "mcap", tmp_path / "back" / "TSign")
        assert_identical(storage, back)
        assert_identical(storage, TaskStorage.open(tmp_path / "back" / "TSign"))


class TestFoxglove:
    def test_every_message_decodes_and_matches_the_storage(self, storage, tmp_path):
        (path,) = export_mcap(storage.root, tmp_path, per="task")
        msgs = decode_all(path)
        assert sorted(msgs) == sorted([FRAME_TOPIC, "/ego", "/objects", "/expert/plan"])
        frames = storage[:]
        assert all(len(v) == len(storage) for v in msgs.values())
        boxes, masks = frames.get(keys.AUX_BOXES).numpy(), frames.get(keys.AUX_BOXES_MASK).numpy()
        col = {n: keys.BOX_FEATURES.index(n) for n in keys.BOX_FEATURES}
        n_cubes = 0
        for i, ((t, scene), (t_plan, plan), (_, ego), (_, frame)) in enumerate(zip(
                msgs["/objects"], msgs["/expert/plan"], msgs["/ego"], msgs[FRAME_TOPIC], strict=True)):
            assert t == t_plan and int(frame[keys.STEP]) == int(frames[keys.STEP][i])
            (entity,) = scene.entities
            assert (entity.frame_id, entity.id, entity.frame_locked) == ("ego", "agents", True)
            assert entity.timestamp.ToNanoseconds() == t and not scene.deletions
            shown = boxes[i][masks[i]]
            assert len(entity.cubes) == len(shown)
            for cube, box in zip(entity.cubes, shown, strict=True):
                assert (cube.pose.position.x, cube.pose.position.y) == (float(box[col["x"]]), float(box[col["y"]]))
                assert (cube.size.x, cube.size.y) == (float(box[col["length"]]), float(box[col["width"]]))
                yaw = yaw_of(cube.pose.orientation)
                assert math.cos(yaw) == pytest.approx(math.cos(box[col["yaw"]]), abs=1e-6)
                assert math.sin(yaw) == pytest.approx(math.sin(box[col["yaw"]]), abs=1e-6)
                assert cube.color.g == pytest.approx(0.6 if box[col["static"]] else 0.2)
            n_cubes += len(entity.cubes)
            check_plan(plan, frames.get(keys.EXPERT_WAYPOINTS)[i].numpy(), t)
            assert ego == dict(zip(keys.EGO_FEATURES, map(float, frames.get(keys.OBS_EGO)[i]), strict=True))
        assert n_cubes == int(masks.sum()) > 0
        # log times: 10 Hz steps, episodes one after the other
        assert [t for t, _ in msgs["/objects"]] == [i * 100_000_000 for i in range(len(storage))]

    def test_model_plan(self, tmp_path):
        st = TaskStorage.create(tmp_path / "Merge", "Merge", capacity=8)
        g = torch.Generator().manual_seed(0)
        td = TensorDict({"obs": {"ego": torch.rand(3, len(keys.EGO_FEATURES), generator=g)},
                         "expert": {"waypoints": torch.rand(3, 10, 2, generator=g)},
                         "model": {"waypoints": torch.rand(3, 10, 2, generator=g)},
                         "episode": torch.full((3,), 7), "step": torch.arange(3)}, [3])
        st.append(td, episodes=[(7, 1, 3)])
        (path,) = export_mcap(st.root, tmp_path / "mcap")
        msgs = decode_all(path)
        assert sorted(msgs) == sorted([FRAME_TOPIC, "/ego", "/expert/plan", "/model/plan"])
        for i, (t, plan) in enumerate(msgs["/model/plan"]):
            check_plan(plan, td["model", "waypoints"][i].numpy(), t)
        assert_identical(st, import_mcap(tmp_path / "mcap", tmp_path / "back" / "Merge"))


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
