"""PackNet: pruning, frozen owned weights (AdamW decay included), task-aware policy, state."""

import io
import pickle

import pytest
import torch
from strategy_helpers import (
    ABILITIES,
    context,
    make_frames,
    plan_outputs,
    sources,
    tiny_model,
    train_task,
)

from dell_rl.data import keys
from dell_rl.lifelong import PackNet, PackNetPolicy, make_strategy
from dell_rl.lifelong.packnet import RETRAIN_STAGE
from dell_rl.objectives import BaselineLoss

#: single frames vs a batch of 4: float rounding only
TOL = {"rtol": 1e-5, "atol": 1e-5}


def head(model):
    ids = {id(p) for p in model.head_parameters()}
    return {n: p.detach().clone() for n, p in model.named_parameters() if id(p) in ids}


@pytest.fixture(scope="module")
def packed():
    """Two tasks with AdamW weight decay; snapshots right after each task."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    model = tiny_model()
    loss = BaselineLoss(model)
    s = make_strategy("packnet")
    s.setup(model)
    data = sources()
    snaps = []
    for i, d in enumerate(data):
        ctx = context(i, d, model, loss)
        stages = []
        train_task(s, ctx, weight_decay=0.5, on_step=lambda st, step, _, seen=stages: seen.append(st.name))
        assert RETRAIN_STAGE in stages
        snaps.append({"head": head(model), "owners": {n: o.clone() for n, o in s.owners.items()},
                      "backbone": [p.detach().clone() for p in model.backbone_parameters()],
                      "wp": plan_outputs(model, data[0].td[:4]), "policy": s.eval_policy(model)})
    torch.set_num_threads(threads)
    return model, loss, s, data, snaps


def test_config_and_stage():
    s = make_strategy("packnet", {"prune_fraction": 0.3})
    assert isinstance(s, PackNet) and s.cfg.post_prune_epochs == 1
    stages = s.plan_task(None, [])
    assert stages[-1].name == RETRAIN_STAGE and not stages[-1].train_backbone
    with pytest.raises(ValueError, match="valid keys: prune_fraction, post_prune_epochs"):
        make_strategy("packnet", {"fraction": 0.3})


def test_pruned_fractions(packed):
    _, _, s, _, snaps = packed
    for name, own0 in snaps[0]["owners"].items():
        w0 = snaps[0]["head"][name]
        n = own0.numel()
        if own0.ndim < 2:
            assert (own0 == 0).all(), name  # biases: task 0 owns them all
            continue
        k = round(0.5 * n)
        assert int((own0 == -1).sum()) == k and int((own0 == 0).sum()) == n - k
        assert (w0[own0 == -1] == 0).all()  # pruned weights are zero after the retrain
        # kept the largest magnitudes
        assert w0[own0 == -1].abs().max() <= w0[own0 == 0].abs().min()
        own1 = snaps[1]["owners"][name]
        assert (own1[own0 == 0] == 0).all()
        free1 = int((own0 == -1).sum())
        assert int((own1 == -1).sum()) == round(0.5 * free1)
        assert int((own1 == 1).sum()) == free1 - round(0.5 * free1)
    assert s.cost()["free_fraction"] == pytest.approx(0.25, abs=0.05)
    assert s.cost()["mask_bytes"] == sum(o.numel() for o in s.owners.values())


def test_earlier_weights_are_bit_identical_after_later_training(packed):
    model, _, _, _, snaps = packed
    now = head(model)
    moved = 0
    for name, own in snaps[1]["owners"].items():
        before, after = snaps[0]["head"][name], now[name]
        assert torch.equal(after[own == 0], before[own == 0]), name  # despite weight decay 0.5
        assert (after[own == -1] == 0).all()
        moved += int((after[own == 1] != before[own == 1]).sum())
    assert moved > 0  # task 1 did learn with its own weights
    for a, b in zip(snaps[1]["backbone"], snaps[0]["backbone"], strict=True):
        assert torch.equal(a, b)


def test_policy_uses_the_weights_of_the_frames_task(packed):
    model, _, _, data, snaps = packed
    policy = snaps[1]["policy"]
    assert isinstance(policy, PackNetPolicy) and policy.abilities == ABILITIES
    before = head(model)
    frames = data[0].td[:4].clone()
    t0, t1 = (keys.task_id(a) for a in ABILITIES)
    outs0 = [policy(frames[i].clone())[keys.MODEL_WAYPOINTS] for i in range(4)]
    assert policy._applied == 0
    # task 0's frames are driven by the model as it was right after task 0 (prune + retrain)
    torch.testing.assert_close(torch.stack(outs0), snaps[0]["wp"], **TOL)
    assert (plan_outputs(model, frames) - snaps[0]["wp"]).abs().max() > 1e-3  # the masks matter
    # the latest task (and abilities not learned yet) use every weight
    for task in (t1, keys.task_id("Merge")):
        f = frames[0].clone()
        f[keys.TASK] = torch.tensor(task)
        torch.testing.assert_close(policy(f)[keys.MODEL_WAYPOINTS], plan_outputs(model, frames[:1])[0],
                                   **TOL)
        assert policy._applied is None
    # the training model is untouched
    assert all(torch.equal(before[n], p) for n, p in head(model).items())
    # a batch mixing tasks is split by task
    mixed = frames[:2].clone()
    mixed[keys.TASK] = torch.tensor([t0, t1])
    out = policy(mixed)[keys.MODEL_WAYPOINTS]
    torch.testing.assert_close(out[0], snaps[0]["wp"][0], **TOL)
    torch.testing.assert_close(out[1], plan_outputs(model, frames[1:2])[0], **TOL)
    assert out.shape == (2, 10, 2) and policy(frames[0].clone())[keys.ACTION].shape == (2,)
    # picklable (evaluation workers), and the copy behaves the same
    clone = pickle.loads(pickle.dumps(policy))
    torch.testing.assert_close(clone(frames[0].clone())[keys.MODEL_WAYPOINTS], snaps[0]["wp"][0],
                               **TOL)


def test_policy_needs_the_task_id(packed):
    frames = make_frames(1, 0)[0].exclude(keys.TASK)
    with pytest.raises(KeyError, match="task"):
        packed[4][1]["policy"](frames)


def test_after_task_zero_grads_and_state_round_trip(packed):
    model, loss, s, data, _ = packed
    buf = io.BytesIO()
    torch.save(s.state_dict(), buf)
    buf.seek(0)
    fresh = make_strategy("packnet")
    fresh.setup(model)
    fresh.load_state_dict(torch.load(buf, weights_only=True))
    assert all(torch.equal(fresh.owners[n], o) for n, o in s.owners.items())
    assert fresh._pruned == [0, 1] and fresh._abilities == ABILITIES
    # the resumed phase masks the same gradients (a resumed stage gets no before_stage)
    for p in model.parameters():
        p.grad = torch.ones_like(p)
    fresh.after_backward(context(1, data[1], model, loss))
    for n, p in model.named_parameters():
        if n in s.owners:
            assert torch.equal(p.grad == 0, s.owners[n] != 1), n
