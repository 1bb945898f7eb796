"""TaskStream: lifelong order, one-task buffers, mixtures."""

import pytest
from storage_frames import episode, episodes

from dell_rl.data import keys
from dell_rl.data.storage import StorageError, TaskStorage
from dell_rl.data.stream import TaskStream


@pytest.fixture
def dataset(tmp_path):
    for ability, n in (("GiveWay", 20), ("EmgBrake", 40)):  # created out of order
        st = TaskStorage.create(tmp_path / ability, ability, capacity=100)
        frames, eps = episodes([(0, n)])
        frames[keys.TASK] = episode(0, n, task=keys.task_id(ability))[keys.TASK]
        st.append(frames, eps)
    return tmp_path


def test_lifelong_order_and_buffers(dataset):
    stream = TaskStream(dataset)
    assert stream.abilities == ["EmgBrake", "GiveWay"] and len(stream) == 2
    assert len(stream["GiveWay"]) == 20 and stream[0].ability == "EmgBrake"
    batch = stream.buffer("GiveWay", batch_size=8).sample()
    assert batch.shape == (8,) and (batch[keys.TASK] == keys.task_id("GiveWay")).all()


def test_mixture(dataset):
    stream = TaskStream(dataset)
    batch = stream.sample(64)
    assert batch.shape == (64,)
    assert set(batch[keys.TASK].tolist()) <= {keys.task_id("EmgBrake"), keys.task_id("GiveWay")}
    only = stream.sample(8, abilities=["GiveWay"])
    assert (only[keys.TASK] == keys.task_id("GiveWay")).all()
    with pytest.raises(ValueError, match="divide"):
        stream.mixture(7)


def test_errors(dataset, tmp_path):
    with pytest.raises(StorageError, match="no task storage"):
        TaskStream(tmp_path / "EmgBrake" / "storage")
    with pytest.raises(StorageError, match="no task storage at .*Merge"):
        TaskStream(dataset, abilities=["Merge"])
    with pytest.raises(KeyError, match="not in the stream"):
        TaskStream(dataset)["TSign"]
