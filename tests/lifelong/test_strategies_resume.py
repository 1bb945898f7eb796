"""ER, PackNet, EWC and LwF under the real LifelongTrainer: a run resumed from a checkpoint
written during the second task ends bit-identical to the uninterrupted run."""

import io

import pytest
import torch
from strategy_helpers import ABILITIES, sources, tiny_model

from dell_rl.data.safe_load import check_plain
from dell_rl.lifelong import make_strategy
from dell_rl.trainers import LifelongTrainer, TrainConfig

CFG = TrainConfig(batch_size=8, epochs_aux=1, epochs=2, lr=1e-3, lr_min=1e-4, weight_decay=0.01,
                  threads=1, device="cpu", logger="none")
STRATEGIES = {
    "er": {"memory_frames": 6},
    "packnet": {},
    "ewc": {"fisher_batches": 2, "batch_size": 4},
    "lwf": {},
}


def _bytes(obj) -> bytes:
    buf = io.BytesIO()
    torch.save(check_plain(obj), buf)  # what save_checkpoint writes: tensors and plain values
    return buf.getvalue()


def _load(raw: bytes):
    return torch.load(io.BytesIO(raw), weights_only=True)


def _trainer(name, checkpoints=None):
    save = None if checkpoints is None else (lambda payload: checkpoints.append(_bytes(payload)))
    strategy = make_strategy(name, STRATEGIES[name])
    return LifelongTrainer(tiny_model(), strategy, CFG, seed=3, save_checkpoint=save, progress=False)


def _task(trainer, data, i, resume=None):
    stream = {ABILITIES[j]: data[j] for j in range(i + 1)}
    return trainer.train_task(i, ABILITIES[i], data[i], ABILITIES[:i], stream=stream, resume=resume)


def _equal_state(a, b):
    if isinstance(a, torch.Tensor):
        return torch.equal(a, b)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal_state(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(_equal_state(x, y) for x, y in zip(a, b, strict=True))
    return a == b


@pytest.mark.parametrize("name", list(STRATEGIES))
def test_resume_during_the_second_task_is_bit_identical(name):
    data = sources()
    checkpoints = []
    full = _trainer(name, checkpoints)
    for i in range(len(data)):
        _task(full, data, i)
    want_model = full.model.state_dict()
    want_strategy = full.strategy.state_dict()
    second = [c for c in map(_load, checkpoints) if c["task_progress"]["index"] == 1]
    assert second, "no checkpoint was written during the second task"
    for ckpt in second:
        resumed = _trainer(name)
        resumed.load_state_dict(ckpt["trainer"])
        _task(resumed, data, 1, resume=ckpt["task_progress"])
        got = resumed.model.state_dict()
        assert all(torch.equal(got[k], v) for k, v in want_model.items()), (name, ckpt["task_progress"])
        assert _equal_state(resumed.strategy.state_dict(), want_strategy), name
        assert resumed.strategy.cost() == full.strategy.cost()
