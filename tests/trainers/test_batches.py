"""The trainer's batch sources: torchrl replay buffers over every kind of frame source, the
same batches as the index path they replaced, and the same trained weights."""

import pytest
import torch
from tensordict import TensorDict
from test_trainer import CFG, frames, model

from dell_rl.data import keys
from dell_rl.data.storage import TaskStorage
from dell_rl.data.stream import ConcatFrames, FramePrefix, FrameStorage, frames_buffer
from dell_rl.lifelong import Strategy
from dell_rl.trainers import LifelongTrainer
from dell_rl.trainers.trainer import IndexBatches, ReplayBatches

KEYS = [keys.OBS_EGO, keys.TASK]


def _stored(tmp_path, td: TensorDict) -> TaskStorage:
    st = TaskStorage.create(tmp_path / "EmgBrake", "EmgBrake", capacity=len(td) + 10)
    td = td.clone()
    td.set(keys.EPISODE, torch.zeros(len(td), dtype=torch.long))
    st.append(td, episodes=[(0, 0, len(td))])
    return TaskStorage.open(st.root)


def _sources(tmp_path):
    a, b = frames(21, 0), frames(12, 1)
    return {"tensordict": a, "task storage": _stored(tmp_path, a), "concat": ConcatFrames([a, b]),
            "prefix": FramePrefix(a, 17)}


def _epoch(source_kind, data, batch_size, seed):
    batches = source_kind(data, batch_size, torch.Generator().manual_seed(seed), KEYS)
    try:
        return [b for b in batches]
    finally:
        batches.close()


@pytest.mark.parametrize("batch_size", [4, 5, 8, 64])
def test_replay_batches_are_the_index_batches(tmp_path, batch_size):
    """Every source, batch sizes leaving a rest of 0, 1 (dropped) and more, a batch larger
    than the task: the replay buffer's epoch is the seeded permutation's, batch by batch."""
    for name, data in _sources(tmp_path).items():
        for seed in (0, 1):
            got, want = _epoch(ReplayBatches, data, batch_size, seed), _epoch(IndexBatches, data, batch_size, seed)
            assert len(got) == len(want), (name, batch_size)
            for g, w in zip(got, want, strict=True):
                assert set(g.keys(True, True)) == set(w.keys(True, True)) == set(KEYS)
                assert all(torch.equal(g[k], w[k]) for k in KEYS), (name, batch_size, seed)
            rows = torch.cat([g[keys.OBS_EGO] for g in got])
            n = len(data) - (len(data) % batch_size == 1)
            assert rows.shape[0] == n and torch.unique(rows, dim=0).shape[0] == n  # each frame once


def test_frame_storage_reads_committed_rows_only_and_is_read_only(tmp_path):
    st = _stored(tmp_path, frames(10, 0))
    st.storage.set(torch.arange(10, 14), st[torch.arange(4)])  # rows past the commit
    store = FrameStorage(st)
    assert len(store) == 10
    with pytest.raises(RuntimeError, match="read-only"):
        store.set(0, st[torch.arange(1)])
    rb = frames_buffer(st, 4, generator=torch.Generator().manual_seed(0))
    seen = torch.cat([rb.sample()["index"] for _ in range(3)])
    assert sorted(seen.tolist()) == list(range(10))


def test_training_on_replay_buffers_gives_the_index_path_weights():
    data = frames(20, 0)
    weights = []
    for source_kind in (ReplayBatches, IndexBatches):
        trainer = LifelongTrainer(model(), Strategy(), CFG, progress=False, batches=source_kind)
        trainer.train_task(0, "EmgBrake", data, [])
        weights.append(trainer.model.state_dict())
    assert LifelongTrainer(model(), Strategy(), CFG, progress=False).batches is ReplayBatches
    for name, w in weights[0].items():
        assert torch.equal(w, weights[1][name]), name
