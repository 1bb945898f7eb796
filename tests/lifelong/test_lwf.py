"""LwF: the loss's keep_outputs, teacher, distillation value and gradient, state round trip."""

import io

import pytest
import torch
from strategy_helpers import (
    configure,
    context,
    make_frames,
    protocol,
    sources,
    tiny_model,
    train_task,
)

from dell_rl.data import keys
from dell_rl.lifelong import LwF, make_strategy
from dell_rl.objectives import BaselineLoss, total_loss


def test_config():
    s = make_strategy("lwf")
    assert isinstance(s, LwF) and (s.cfg.alpha, s.cfg.temperature, s.cfg.waypoint_coef) == (1.0, 2.0, 1.0)
    with pytest.raises(ValueError, match="valid keys: alpha, temperature, waypoint_coef"):
        make_strategy("lwf", {"T": 1.0})


def test_loss_keep_outputs_writes_the_model_outputs_into_the_batch():
    model = tiny_model()
    loss = BaselineLoss(model)
    batch = make_frames(3, 0)
    loss(batch)
    assert keys.MODEL_WAYPOINTS not in batch.keys(True)  # off by default
    loss.keep_outputs = True
    model.eval()
    out = loss(batch)
    wp = batch.get(keys.MODEL_WAYPOINTS)
    assert wp.shape == (3, 10, 2) and wp.grad_fn is not None
    assert batch.get(keys.MODEL_TARGET_SPEED_LOGITS).shape == (3, keys.NUM_SPEED_CLASSES)
    with torch.no_grad():
        ref = model(make_frames(3, 0))
    torch.testing.assert_close(wp.detach(), ref.get(keys.MODEL_WAYPOINTS))
    assert "model" not in out.keys()  # the loss output is unchanged
    assert BaselineLoss(model, keep_outputs=True).keep_outputs


def test_first_task_has_no_teacher_and_later_tasks_distil():
    model = tiny_model()
    loss = BaselineLoss(model)
    data = sources()
    s = make_strategy("lwf")
    s.setup(model)
    terms = []
    train_task(s, context(0, data[0], model, loss),
               on_step=lambda st, step, losses: terms.append("loss_lwf" in losses.keys()))
    assert s.teacher is None and not any(terms)
    assert s.cost()["extra_memory_bytes"] == 0

    after_task0 = {k: v.clone() for k, v in model.state_dict().items()}
    values = []
    ctx = context(1, data[1], model, loss)
    calls = []
    handle = model.register_forward_hook(lambda mod, *a: calls.append(mod is model))
    train_task(s, ctx, lr=3e-2, on_step=lambda st, step, losses: values.append(losses["loss_lwf"].item()))
    handle.remove()
    # one student forward per step, the loss's own (the teacher, a copy, has the hook too)
    assert sum(calls) == len(values) == len(calls) / 2
    assert values[0] < 1e-5  # student == teacher at the start of the task
    assert values[-1] > 1e-4  # the student moved away
    # the teacher is the frozen model of task 0
    assert all(torch.equal(v, after_task0[k]) for k, v in s.teacher.state_dict().items())
    assert not any(p.requires_grad for p in s.teacher.parameters()) and not s.teacher.training
    nbytes = sum(v.numel() * v.element_size() for v in after_task0.values())
    assert s.cost()["extra_memory_bytes"] == nbytes


def test_penalty_gradient_and_fallback_without_kept_outputs():
    model = tiny_model()
    loss = BaselineLoss(model)
    data = sources()
    s = make_strategy("lwf", {"alpha": 2.0})
    s.setup(model)
    ctx = context(1, data[1], model, loss)
    s.before_task(ctx)
    configure(model, loss, protocol(1)[0])
    with torch.no_grad():
        for p in model.head_parameters():
            p.add_(0.05 * torch.randn_like(p))
    batch = data[1][torch.arange(4)]
    loss.keep_outputs = False  # a loss that does not keep its outputs: the penalty recomputes
    value = s.penalty(ctx, batch, None)["loss_lwf"]
    kept = data[1][torch.arange(4)]
    loss.keep_outputs = True
    loss(kept)
    torch.testing.assert_close(s.penalty(ctx, kept, None)["loss_lwf"], value)
    assert value.item() > 0
    model.zero_grad()
    value.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.head_parameters())
    assert all(p.grad is None for p in model.backbone_parameters())
    # the value is the documented formula
    with torch.no_grad():
        t = s.teacher(batch.clone())
        st = model(batch.clone())
    kl = torch.nn.functional.kl_div((st[keys.MODEL_TARGET_SPEED_LOGITS] / 2).log_softmax(-1),
                                    (t[keys.MODEL_TARGET_SPEED_LOGITS] / 2).log_softmax(-1),
                                    reduction="batchmean", log_target=True)
    sl1 = torch.nn.functional.smooth_l1_loss(st[keys.MODEL_WAYPOINTS], t[keys.MODEL_WAYPOINTS])
    torch.testing.assert_close(value.detach(), 2.0 * (4 * kl + sl1), rtol=1e-4, atol=1e-6)


def test_state_round_trip_keeps_the_teacher():
    model = tiny_model()
    loss = BaselineLoss(model)
    data = sources()
    s = make_strategy("lwf")
    s.setup(model)
    ctx = context(1, data[1], model, loss)
    s.before_task(ctx)
    configure(model, loss, protocol(1)[0])
    with torch.no_grad():  # the student has moved since the task began
        for p in model.head_parameters():
            p.add_(0.05)
    buf = io.BytesIO()
    torch.save(s.state_dict(), buf)
    buf.seek(0)
    fresh = make_strategy("lwf")
    fresh.setup(model)
    fresh.load_state_dict(torch.load(buf, weights_only=True))
    assert all(torch.equal(a, b) for a, b in zip(fresh.teacher.state_dict().values(),
                                                 s.teacher.state_dict().values(), strict=True))
    batch = data[1][torch.arange(4)]
    fresh.process_batch(ctx, batch, 0)  # a resumed run: sets keep_outputs without before_task
    total_loss(loss(batch))
    assert fresh.penalty(ctx, batch, None)["loss_lwf"].item() == pytest.approx(
        s.penalty(ctx, batch, None)["loss_lwf"].item(), rel=1e-6)
    fresh.before_task(ctx)  # the same task again: the saved teacher stays
    assert fresh.penalty(ctx, batch, None)["loss_lwf"].item() > 1e-4
