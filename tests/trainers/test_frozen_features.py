"""FrozenFeatures: a frozen perception's fused features computed once, and the trainer planning from them."""

import dataclasses

import pytest
import torch
from test_trainer import CFG, frames, model

from dell_rl.data import keys
from dell_rl.data.stream import ConcatFrames
from dell_rl.lifelong import ExperienceReplay, ExperienceReplayConfig, Strategy
from dell_rl.trainers import FrozenFeatures, LifelongTrainer


def frozen(arch: str = "baseline"):
    m = model(arch).eval()
    m.compute_aux = False
    m.requires_grad_(False)
    return m


def perceived(m, data, rows):
    with torch.no_grad():
        return m.perceive(data[rows].select(*m.in_keys))[1]


def test_the_table_holds_each_frames_perceived_features():
    m, data = frozen(), frames(23, 0)
    features = FrozenFeatures(m, chunk=8)
    rows = torch.tensor([22, 0, 9, 15])
    got = features.frames(data)[rows]
    assert torch.allclose(got.get(keys.MODEL_FUSED), perceived(m, data, rows), atol=1e-5)
    assert torch.equal(got.get(keys.OBS_EGO), data[rows].get(keys.OBS_EGO))
    assert features.frames_perceived == 23
    features.frames(data)  # the same data: nothing to compute
    assert features.frames_perceived == 23


def test_a_table_grown_at_its_end_is_bit_for_bit_the_table_built_at_once():
    """What a resumed run relies on: after a DAgger round the table computes the new rows (and its
    last partial chunk again) in chunks aligned to the data's rows, as a table built from scratch."""
    m = frozen()
    expert, dagger = frames(21, 0), frames(14, 1)
    grown = FrozenFeatures(m, chunk=8)
    grown.update(expert)
    grown.update(ConcatFrames([expert, dagger]))
    assert grown.frames_perceived == 21 + (35 - 16)  # rows 16..20 again, with the new ones
    once = FrozenFeatures(m, chunk=8)
    once.update(ConcatFrames([expert, dagger]))
    assert torch.equal(grown.table, once.table)
    with pytest.raises(ValueError, match="clear"):
        grown.update(expert)  # shrinking data is other data


def test_attach_perceives_the_frames_a_strategy_appended():
    m, data = frozen(), frames(12, 0)
    features = FrozenFeatures(m, chunk=4)
    sampled, fused = features.take(features.frames(data)[torch.arange(5)])
    assert list(sampled.keys(True, True)) == list(data.keys(True, True))
    batch = torch.cat([sampled, data[torch.arange(7, 10)].select(*sampled.keys(True, True))])
    out = features.attach(batch, fused)
    assert torch.equal(out.get(keys.MODEL_FUSED)[:5], fused)
    assert torch.allclose(out.get(keys.MODEL_FUSED)[5:], perceived(m, data, torch.arange(7, 10)), atol=1e-5)
    with pytest.raises(RuntimeError, match="append frames, not drop them"):
        features.attach(batch[:3], fused)


def test_the_model_reads_a_given_fused_only_inside_reading_fused():
    m, data = frozen(), frames(4, 0)
    td = data.select(*m.in_keys)
    stale = torch.zeros(4, keys.NUM_WAYPOINTS + 1, m.cfg.dim)
    fresh = m(td.clone())
    outside = m(td.clone().set(keys.MODEL_FUSED, stale))  # an output key in the input: recomputed
    assert torch.equal(outside.get(keys.MODEL_WAYPOINTS), fresh.get(keys.MODEL_WAYPOINTS))
    with m.reading_fused():
        inside = m(td.clone().set(keys.MODEL_FUSED, fresh.get(keys.MODEL_FUSED)))
        without = m(td.clone())  # no model/fused: perceived as always
    assert torch.equal(inside.get(keys.MODEL_WAYPOINTS), fresh.get(keys.MODEL_WAYPOINTS))
    assert torch.equal(without.get(keys.MODEL_WAYPOINTS), fresh.get(keys.MODEL_WAYPOINTS))
    m.compute_aux = True
    with pytest.raises(RuntimeError, match="compute_aux off"), m.reading_fused():
        pass


def backbone_calls(m):
    calls = []
    handle = m.backbone.register_forward_hook(lambda mod, args, out: calls.append(args[0].shape[0]))
    return calls, handle


@pytest.mark.parametrize("arch", ["baseline", "dell"])
@pytest.mark.parametrize("strategy", ["finetune", "er"])
def test_a_frozen_backbone_task_perceives_its_frames_once_and_trains_as_before(arch, strategy):
    """Task 2 with the table: the backbone runs over the task's frames once (plus experience
    replay's memory frames, every step), and the weights end where perceiving every batch
    takes them, to float rounding."""
    def run(frozen_features):
        m = model(arch)
        strat = Strategy() if strategy == "finetune" else ExperienceReplay(ExperienceReplayConfig(memory_frames=8))
        trainer = LifelongTrainer(m, strat, dataclasses.replace(CFG, frozen_features=frozen_features),
                                  progress=False)
        first = frames(24, 0)
        trainer.train_task(0, "EmgBrake", first, [])
        calls, handle = backbone_calls(m)
        trainer.train_task(1, "TSign", frames(24, 1), ["EmgBrake"], stream={"EmgBrake": first})
        handle.remove()
        return m, calls

    plain, plain_calls = run(False)
    cached, cached_calls = run(True)
    refit = 24 if arch == "dell" else 0  # the feature space's refit at the stage's start
    replayed = sum(cached_calls) - 24 - refit
    assert plain_calls and sum(plain_calls) == 2 * 24 + refit + (replayed if strategy == "er" else 0)
    assert (replayed > 0) == (strategy == "er")
    for a, b in zip(plain.parameters(), cached.parameters(), strict=True):
        assert torch.allclose(a, b, atol=1e-4)
