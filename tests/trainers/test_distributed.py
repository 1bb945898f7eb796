"""Data-parallel training (dell_rl.trainers.distributed): the epoch shards, the bad-input
errors, and every strategy trained on 2 real gloo ranks — the ranks stay identical, and with a
frozen backbone (no batch norm in train mode) they reach the weights of one process on the same
global batches."""

import os
import socket
import time

import pytest
import torch
from test_trainer import frames, model
from torchrun_helpers import assert_same, gloo_available, leaves

from dell_rl.lifelong import make_strategy
from dell_rl.trainers import LifelongTrainer, TrainConfig, rank_batch_size
from dell_rl.trainers.checkpoint import CheckpointError
from dell_rl.trainers.distributed import World, epoch_shard

CFG = TrainConfig(batch_size=8, epochs_aux=1, epochs=2, logger="none", threads=1)
ABILITIES = ["EmgBrake", "TSign", "Merge"]
#: strategy -> its config: every strategy with state or loss terms of its own, and DeLL's refits
STRATEGIES = {"finetune": None, "er": {"memory_frames": 12}, "ewc": {"fisher_batches": 2, "batch_size": 4},
              "lwf": None, "packnet": None, "dell": None}


@pytest.mark.parametrize(("n", "batch", "size"), [(10, 4, 2), (37, 8, 2), (37, 8, 4), (41, 6, 3), (5, 4, 2)])
def test_epoch_shards_split_every_global_batch_among_the_ranks(n, batch, size):
    one, _, steps1 = epoch_shard(n, batch, torch.Generator().manual_seed(3))
    shards = [epoch_shard(n, batch, torch.Generator().manual_seed(3), World(r, size)) for r in range(size)]
    per_rank, steps = shards[0][1], shards[0][2]
    assert per_rank == batch // size and all(s[1:] == (per_rank, steps) for s in shards)
    assert len({len(s[0]) for s in shards}) == 1  # the same steps of the same sizes on every rank
    rows = [s[0] for s in shards]
    assert len(torch.cat(rows).unique()) == sum(map(len, rows))  # disjoint
    full, rest = divmod(n, batch)
    for k in range(full):  # step k of the ranks together is step k of one process
        got = torch.cat([r[k * per_rank:(k + 1) * per_rank] for r in rows])
        assert got.tolist() == one[k * batch:(k + 1) * batch].tolist()
    last = rest // size if rest >= 2 * size else 0
    assert steps == full + bool(last) and len(rows[0]) == full * per_rank + last
    assert steps1 == full + (rest >= 2)


def test_the_world_comes_from_the_torchrun_environment():
    assert World.from_env({}) == World(0, 1, 0)
    assert World.from_env({"WORLD_SIZE": "4", "RANK": "3", "LOCAL_RANK": "1"}) == World(3, 4, 1)
    with pytest.raises(ValueError, match="torchrun sets integers"):
        World.from_env({"WORLD_SIZE": "two"})
    with pytest.raises(ValueError, match="not a place in a world"):
        World.from_env({"WORLD_SIZE": "2", "RANK": "2"})


def test_a_batch_the_ranks_cannot_share_is_refused_with_the_fix():
    assert rank_batch_size(CFG, World(0, 1)) == 8 and rank_batch_size(CFG, World(1, 4)) == 2
    with pytest.raises(ValueError, match=r"batch_size=8 does not divide among 3 ranks.*--set train.batch_size=6"):
        rank_batch_size(CFG, World(0, 3))
    with pytest.raises(ValueError, match="batch norm needs 2: set train.batch_size >= 16"):
        rank_batch_size(CFG, World(0, 8))


def test_a_checkpoint_resumes_with_the_world_size_that_wrote_it():
    trainer = LifelongTrainer(model(), make_strategy("finetune"), CFG, progress=False)
    state = {**trainer.state_dict(), "world_size": 2, "torch_rng_ranks": [torch.get_rng_state()] * 2}
    with pytest.raises(CheckpointError, match="2-process run.*resume it with torchrun --nproc_per_node 2"):
        trainer.load_state_dict(state)


# --- two real ranks ------------------------------------------------------------------------------
def _train(name: str) -> dict:
    """Tasks 1 and 2 of a stream (the backbone frozen, as after task 1) with strategy ``name``."""
    strategy = make_strategy(name, STRATEGIES[name])
    net = model("dell" if name == "dell" else "baseline")
    trainer = LifelongTrainer(net, strategy, CFG, seed=1, progress=False)
    data = {a: frames(28, i) for i, a in enumerate(ABILITIES)}  # 3 batches of 8 and one of 4
    seen = []
    for i in (1, 2):
        history = ABILITIES[:i]
        stats = trainer.train_task(i, ABILITIES[i], data[ABILITIES[i]], history,
                                   stream={a: data[a] for a in history})
        seen.append(stats["frames_seen"])
    return {"model": net.state_dict(), "strategy": strategy.state_dict(), "frames_seen": seen}


def _rank(rank: int, size: int, port: int, out) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(size),
                      RANK=str(rank), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    torch.save({name: _train(name) for name in STRATEGIES}, out / f"rank{rank}.pt")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def two_ranks(tmp_path_factory):
    """Every strategy trained on 2 gloo ranks (spawned processes): each rank's final states."""
    if not gloo_available():
        pytest.skip("torch.distributed with the gloo backend is not available")
    out = tmp_path_factory.mktemp("ranks")
    ctx = torch.multiprocessing.spawn(_rank, args=(2, _free_port(), out), nprocs=2, join=False)
    deadline = time.monotonic() + 240
    while not ctx.join(timeout=5):
        if time.monotonic() > deadline:
            for p in ctx.processes:
                p.kill()
            pytest.fail("the 2-rank training did not finish in 240 s")
    return [torch.load(out / f"rank{r}.pt", weights_only=True) for r in range(2)]


@pytest.mark.parametrize("name", list(STRATEGIES))
def test_two_ranks_hold_the_same_weights_and_strategy_state(two_ranks, name, one_thread):
    a, b = (r[name] for r in two_ranks)
    assert_same(a, b, name)
    if name == "dell":
        assert int(a["model"]["trajectory_space.active"].sum()) >= 1
        assert int(a["model"]["feature_space.active"].sum()) >= 1


@pytest.mark.parametrize("name", [n for n in STRATEGIES if n != "dell"])
def test_two_ranks_take_the_steps_of_one_process(two_ranks, name, one_thread):
    """With the backbone frozen (batch norm in eval mode) a step's loss is the mean over its
    frames, so the mean of the two ranks' gradients is one process's gradient on the same global
    batch: the weights agree up to rounding (ER replays the same memory frames, shared out)."""
    ref = _train(name)
    got = two_ranks[0][name]
    assert got["frames_seen"] == ref["frames_seen"]
    for (path, want), (_, have) in zip(leaves(ref["model"]), leaves(got["model"]), strict=True):
        if want.is_floating_point():
            torch.testing.assert_close(have, want, rtol=1e-5, atol=1e-6, msg=f"{name} {path}")
        else:
            assert torch.equal(have, want), f"{name} {path}"
