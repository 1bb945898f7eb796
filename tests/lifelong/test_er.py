"""Experience replay: reservoir memory, mixed batches, state round trip, registry."""

import io

import pytest
import torch
from strategy_helpers import ABILITIES, FrameSource, context, run_stream
from tensordict import TensorDict

from dell_rl.data import keys
from dell_rl.data.storage import TaskStorage
from dell_rl.lifelong import ExperienceReplay, TaskContext, make_strategy


def light(n, task):
    return FrameSource(TensorDict({"x": torch.arange(n) + 1000 * task,
                                   keys.TASK: torch.full((n,), task)}, [n]))


def offer(er, datas, seed=0):
    for i, d in enumerate(datas):
        ctx = TaskContext(i, keys.ABILITIES[i], d, None, None, seed, history=list(keys.ABILITIES[:i]))
        er.before_task(ctx)
        er.after_task(ctx)


def test_registry_and_config_errors():
    er = make_strategy("er", {"memory_frames": 10})
    assert isinstance(er, ExperienceReplay) and er.cfg.memory_frames == 10
    assert er.cfg.replay_fraction == 0.5
    with pytest.raises(ValueError, match="valid keys: memory_frames, replay_fraction"):
        make_strategy("er", {"memory": 10})
    with pytest.raises(ValueError, match="replay_fraction"):
        make_strategy("er", {"replay_fraction": 1.0})


def test_reservoir_is_bounded_and_uniform_over_the_stream():
    per_task = torch.zeros(3)
    for seed in range(20):
        er = make_strategy("er", {"memory_frames": 60})
        datas = [light(200, t) for t in range(3)]
        offer(er, datas[:1], seed)
        assert len(er.memory) == 60 and (er.memory[:, 0] == 0).all()
        offer_all = make_strategy("er", {"memory_frames": 60})
        offer(offer_all, datas, seed)
        mem = offer_all.memory
        assert len(mem) == 60
        assert len({tuple(r) for r in mem.tolist()}) == 60  # no frame held twice
        per_task += torch.bincount(mem[:, 0], minlength=3)
        assert offer_all.cost()["frames_seen"] == 600
    # uniform over all 600 frames: 20 of each task on average (sd of the mean ~0.8)
    assert torch.allclose(per_task / 20, torch.full((3,), 20.0), atol=3.0), per_task / 20


def test_small_tasks_fill_the_memory_completely():
    er = make_strategy("er", {"memory_frames": 50})
    offer(er, [light(20, 0), light(20, 1)])
    assert len(er.memory) == 40  # everything fits
    assert sorted(er.memory[:, 0].tolist()) == [0] * 20 + [1] * 20


@pytest.mark.parametrize(("fraction", "extra"), [(0.5, 8), (0.25, 3)])
def test_batches_mix_in_earlier_frames_in_the_stated_share(fraction, extra):
    er = make_strategy("er", {"memory_frames": 10, "replay_fraction": fraction})
    _, _, data, seen = run_stream(er)
    t0, t1 = (keys.task_id(a) for a in ABILITIES)
    assert all(b.shape[0] == 8 for b in seen[0])  # nothing to replay during the first task
    for b in seen[1]:
        assert b.shape[0] == 8 + extra
        assert (b[keys.TASK][:8] == t1).all() and (b[keys.TASK][8:] == t0).all()
        # the replayed frames are frames of the first task, labels included
        refs = b[keys.OBS_EGO][8:]
        assert all(any(torch.equal(r, f) for f in data[0].td[keys.OBS_EGO]) for r in refs)
    assert len(er.memory) == 10
    cost = er.cost()
    assert cost["extra_frames"] == extra * len(seen[1])
    frame_bytes = data[0].td[:1].bytes()
    assert cost["extra_memory_bytes"] == 10 * frame_bytes and cost["memory_frames"] == 10


def _save_load(state):
    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    return torch.load(buf, weights_only=True)


def test_state_round_trip_draws_the_same_batches():
    datas = [light(30, 0), light(30, 1)]
    er = make_strategy("er", {"memory_frames": 12})
    offer(er, datas[:1])
    ctx = context(1, datas[1], None, None)
    er.before_task(ctx)
    first = er.process_batch(ctx, datas[1][torch.arange(4)], step=0)
    state = _save_load(er.state_dict())

    resumed = make_strategy("er", {"memory_frames": 12})
    resumed.load_state_dict(state)
    # a resumed trainer skips before_task: the sources come from ctx.state["stream"]
    ctx2 = context(1, datas[1], None, None, stream={ABILITIES[0]: datas[0], ABILITIES[1]: datas[1]})
    for step in (1, 2, 3):
        a = er.process_batch(ctx, datas[1][torch.arange(4)], step)
        b = resumed.process_batch(ctx2, datas[1][torch.arange(4)], step)
        assert (a == b).all()
    assert not (er.process_batch(ctx, datas[1][torch.arange(4)], 5)["x"]
                == first["x"]).all()  # other steps draw other frames
    assert resumed.cost()["extra_frames"] == er.cost()["extra_frames"] - 4  # er also drew step 5


def test_missing_source_after_resume_is_explained():
    datas = [light(30, 0), light(30, 1)]
    er = make_strategy("er", {"memory_frames": 5})
    offer(er, datas[:1])
    resumed = make_strategy("er", {"memory_frames": 5})
    resumed.load_state_dict(er.state_dict())
    with pytest.raises(RuntimeError, match="attach"):
        resumed.process_batch(context(1, datas[1], None, None), datas[1][torch.arange(4)], 0)
    resumed.attach({ABILITIES[0]: datas[0]})
    assert resumed.process_batch(context(1, datas[1], None, None), datas[1][torch.arange(4)], 0).shape == (8,)


def test_task_storage_sources_reopen_from_the_state(tmp_path):
    n = 12
    frames = TensorDict({"obs": {"ego": torch.rand(n, len(keys.EGO_FEATURES))}, keys.TASK: torch.zeros(n, dtype=torch.long),
                         keys.EPISODE: torch.zeros(n, dtype=torch.long)}, [n])
    st = TaskStorage.create(tmp_path / "EmgBrake", "EmgBrake", capacity=n)
    st.append(frames, [(0, 100, n)])
    er = make_strategy("er", {"memory_frames": 6})
    ctx = context(0, st, None, None)
    er.before_task(ctx)
    er.after_task(ctx)
    resumed = make_strategy("er", {"memory_frames": 6})
    resumed.load_state_dict(_save_load(er.state_dict()))
    cur = TensorDict({"obs": {"ego": torch.rand(4, len(keys.EGO_FEATURES))}, keys.TASK: torch.ones(4, dtype=torch.long),
                      keys.EPISODE: torch.zeros(4, dtype=torch.long)}, [4])
    out = resumed.process_batch(context(1, FrameSource(cur), None, None), cur, 0)
    assert out.shape == (8,) and (out[keys.TASK][4:] == 0).all()
    rows = resumed.memory[:, 1]
    assert all(any(torch.equal(r, f) for f in frames["obs", "ego"][rows]) for r in out["obs", "ego"][4:])


def test_reservoir_keeps_what_torchrls_max_value_writer_keeps():
    """The memory holds the frames a TensorDictMaxValueWriter ranking by priority would keep."""
    from torchrl.data import LazyTensorStorage, TensorDictMaxValueWriter, TensorDictReplayBuffer

    from dell_rl.lifelong.er import _SALT

    datas = [light(40, t) for t in range(3)]
    er = make_strategy("er", {"memory_frames": 15})
    offer(er, datas, seed=4)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(15), writer=TensorDictMaxValueWriter(rank_key="p"))
    for i, d in enumerate(datas):
        ctx = TaskContext(i, keys.ABILITIES[i], d, None, None, 4)
        p = torch.rand(len(d), generator=ctx.generator(_SALT))  # the strategy's priorities
        rb.extend(TensorDict({"p": p, "ref": torch.stack([torch.full((len(d),), i), torch.arange(len(d))], 1)},
                             [len(d)]))
    kept = rb.storage[: len(rb)]["ref"]
    assert sorted(map(tuple, kept.tolist())) == sorted(map(tuple, er.memory.tolist()))
