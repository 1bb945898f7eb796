"""EWC: Fisher estimate, penalty value and gradient, online accumulation, state round trip."""

import io

import pytest
import torch
from strategy_helpers import context, run_stream, sources, tiny_model

from dell_rl.lifelong import EWC, make_strategy
from dell_rl.objectives import BaselineLoss

SMALL = {"fisher_batches": 2, "batch_size": 4}


def test_config():
    s = make_strategy("ewc")
    assert isinstance(s, EWC)
    assert (s.cfg.lam, s.cfg.fisher_batches, s.cfg.batch_size, s.cfg.online, s.cfg.gamma) == (100.0, 20, 16, True, 1.0)
    with pytest.raises(ValueError, match="valid keys: lam, fisher_batches, batch_size, online, gamma"):
        make_strategy("ewc", {"lambda": 1.0})


def test_fisher_is_seeded_and_leaves_the_model_as_it_was():
    model = tiny_model()
    loss = BaselineLoss(model)
    data = sources()
    s = make_strategy("ewc", SMALL)
    model.train()
    grads = {n: torch.full_like(p, 7.0) for n, p in model.named_parameters()}
    for n, p in model.named_parameters():
        p.grad = grads[n].clone()
    ctx = context(0, data[0], model, loss)
    f1 = s.estimate_fisher(ctx)
    f2 = s.estimate_fisher(ctx)
    assert model.training
    assert all(torch.equal(p.grad, grads[n]) for n, p in model.named_parameters())
    assert set(f1) == {n for n, _ in model.named_parameters()}
    assert all(torch.equal(f1[n], f2[n]) for n in f1)
    assert all((f >= 0).all() for f in f1.values()) and sum(float(f.sum()) for f in f1.values()) > 0
    other = s.estimate_fisher(context(0, data[0], model, loss, seed=1))
    assert any(not torch.equal(f1[n], other[n]) for n in f1)


def test_penalty_zero_at_the_anchor_positive_away_and_pulls_back():
    s = make_strategy("ewc", {**SMALL, "lam": 10.0})
    model, loss, data, _ = run_stream(s, data=sources()[:1])  # learn task 0 only
    ctx = context(1, data[0], model, loss)
    assert s.penalty(ctx, None, None)["loss_ewc"].item() == 0.0
    # anchor is the model after task 0
    assert all(torch.equal(s.anchor[n], p) for n, p in model.named_parameters())
    head = [(n, p) for n, p in model.named_parameters() if id(p) in {id(q) for q in model.head_parameters()}]
    with torch.no_grad():
        for _, p in head:
            p.add_(0.1 * torch.randn_like(p))
    value = s.penalty(ctx, None, None)["loss_ewc"]
    expected = 10.0 * sum((s.fisher[n] * (p - s.anchor[n]) ** 2).sum() for n, p in head)
    assert value.item() > 0
    torch.testing.assert_close(value, expected)
    model.zero_grad()
    value.backward()
    for n, p in head:  # gradient 2·λ·F·(θ−θ*): a descent step moves θ toward θ*
        torch.testing.assert_close(p.grad, 20.0 * s.fisher[n] * (p - s.anchor[n]))
        assert float((p.grad * (p - s.anchor[n])).sum().detach()) >= 0
    with torch.no_grad():
        for _, p in head:
            p.sub_(1e-3 * p.grad)
    assert s.penalty(ctx, None, None)["loss_ewc"].item() < value.item()
    # frozen parameters are left out
    for p in model.parameters():
        p.requires_grad_(False)
    assert s.penalty(ctx, None, None) == {}


def test_online_accumulates_and_separate_keeps_one_pair_per_task():
    online = make_strategy("ewc", SMALL)
    model, loss, data, _ = run_stream(online)
    separate = make_strategy("ewc", {**SMALL, "online": False})
    run_stream(separate)
    assert len(separate.tasks) == 2 and online.tasks == []
    # the same seeds and data: online F = F_0 + F_1 (gamma 1) over the parameters both saw
    f0, f1 = separate.tasks[0][0], separate.tasks[1][0]
    for n, f in online.fisher.items():
        want = f0[n] + f1[n] if n in f1 else f0[n]
        torch.testing.assert_close(f, want)
    assert set(f1) < set(f0)  # the frozen backbone has no Fisher for task 1
    before = dict(online.fisher)
    online.after_task(context(1, data[1], model, loss))  # a repeated hook does not count twice
    assert all(torch.equal(online.fisher[n], f) for n, f in before.items())
    assert online.cost()["extra_memory_bytes"] == 2 * sum(f.numel() * 4 for f in online.fisher.values())


def test_state_round_trip():
    s = make_strategy("ewc", SMALL)
    model, loss, data, _ = run_stream(s, data=sources()[:1])
    with torch.no_grad():
        for p in model.head_parameters():
            p.add_(0.05)
    ctx = context(1, data[0], model, loss)
    buf = io.BytesIO()
    torch.save(s.state_dict(), buf)
    buf.seek(0)
    fresh = make_strategy("ewc", SMALL)
    fresh.setup(model)
    fresh.load_state_dict(torch.load(buf, weights_only=True))
    assert fresh.penalty(ctx, None, None)["loss_ewc"].item() == s.penalty(ctx, None, None)["loss_ewc"].item()
    fresh.after_task(context(0, data[0], model, loss))  # task 0 is done already: no-op
    assert all(torch.equal(fresh.fisher[n], f) for n, f in s.fisher.items())
