"""Elastic weight consolidation (``ewc``; Kirkpatrick et al. 2017, online form of Schwarz et al.).

After each task, :meth:`EWC.after_task` estimates the empirical Fisher information of every
trainable parameter: the mean over ``fisher_batches`` batches (``batch_size`` frames drawn with
``ctx.generator``) of the squared gradient of the task's total loss, with the model in eval mode
(batch-norm statistics are not touched), and stores the parameters ``θ*``. Later tasks add

    ``loss_ewc = lam · Σ_i F_i (θ_i − θ*_i)²``

to their loss. ``online=True`` keeps one Fisher, ``F ← gamma · F + F_task``, and the latest
``θ*`` (one penalty); ``online=False`` keeps one ``(F, θ*)`` pair per task and sums the
penalties. Parameters that are frozen now (the backbone after task 1) are left out of the
penalty: their term is constant. ``lam`` = 100 is a starting point, not a tuned value: the
Fisher's scale depends on the loss, so sweep it (Avalanche leaves ``ewc_lambda`` to the user).

Example:
    >>> import torch
    >>> from dell_rl.lifelong import make_strategy
    >>> s = make_strategy("ewc", {"lam": 10.0})
    >>> s.cfg.fisher_batches, s.cfg.online
    (20, True)
    >>> lin = torch.nn.Linear(2, 1)
    >>> _ = torch.nn.init.constant_(lin.weight, 0.5)  # (0.5 + 1) - 0.5 is exact in float32
    >>> s.fisher, s.anchor = {"weight": torch.ones(1, 2)}, {"weight": lin.weight.detach() + 1.0}
    >>> s.penalty_of(lin)
    tensor(20., grad_fn=<MulBackward0>)
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from torch import nn

from dell_rl.lifelong.strategy import Strategy, StrategyConfig, TaskContext

__all__ = ["EWC", "EWCConfig"]

_SALT = 0x455743  # "EWC"


@dataclass(frozen=True)
class EWCConfig(StrategyConfig):
    """Knobs of ``ewc``.

    Attributes:
        lam: weight λ of the penalty (a starting point; sweep it).
        fisher_batches: batches the Fisher is averaged over, per task.
        batch_size: frames per Fisher batch.
        online: one running Fisher (``gamma``-decayed) instead of one per task.
        gamma: decay of the running Fisher (online EWC); 1.0 sums the tasks' Fishers.
    """

    lam: float = 100.0
    fisher_batches: int = 20
    batch_size: int = 16
    online: bool = True
    gamma: float = 1.0

    def __post_init__(self) -> None:
        if float(self.lam) < 0:
            raise ValueError(f"lam must be >= 0, got {self.lam}")
        if int(self.fisher_batches) < 1 or int(self.batch_size) < 1:
            raise ValueError("fisher_batches and batch_size must be >= 1")
        if not 0.0 <= float(self.gamma) <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {self.gamma}")


class EWC(Strategy):
    """Quadratic penalty toward earlier tasks' parameters, weighted by their Fisher.

    Attributes:
        fisher: parameter name → Fisher (online; for ``online=False`` the latest task's).
        anchor: parameter name → ``θ*`` (online; for ``online=False`` the latest task's).
        tasks: ``online=False``: one ``(fisher, anchor)`` pair per learned task.
    """

    name: ClassVar[str] = "ewc"
    config_class: ClassVar[type] = EWCConfig
    cfg: EWCConfig

    def __init__(self, cfg: EWCConfig | None = None) -> None:
        super().__init__(cfg)
        self.fisher: dict[str, torch.Tensor] = {}
        self.anchor: dict[str, torch.Tensor] = {}
        self.tasks: list[tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]] = []
        self._done: list[int] = []

    # --- Fisher --------------------------------------------------------------------------------
    def estimate_fisher(self, ctx: TaskContext) -> dict[str, torch.Tensor]:
        """Empirical Fisher of ``ctx.model``'s trainable parameters on ``ctx.data``."""
        from dell_rl.objectives.driving import total_loss

        model = ctx.model
        params = {n: p for n, p in model.named_parameters() if p.requires_grad}
        saved_grads = {n: p.grad for n, p in params.items()}
        was_training = model.training
        g = ctx.generator(_SALT)
        n = len(ctx.data)
        fisher = {name: torch.zeros_like(p) for name, p in params.items()}
        model.eval()
        try:
            for _ in range(int(self.cfg.fisher_batches)):
                idx = torch.randint(n, (int(self.cfg.batch_size),), generator=g)
                batch = ctx.data[idx]
                if getattr(ctx.loss, "in_keys", None):
                    batch = batch.select(*ctx.loss.in_keys, strict=False)
                batch = batch.to(ctx.device)
                for p in params.values():
                    p.grad = None
                total_loss(ctx.loss(batch)).backward()
                for name, p in params.items():
                    if p.grad is not None:
                        fisher[name] += p.grad.detach() ** 2
        finally:
            model.train(was_training)
            for name, p in params.items():
                p.grad = saved_grads[name]
        return {name: f / int(self.cfg.fisher_batches) for name, f in fisher.items()}

    def after_task(self, ctx: TaskContext) -> None:
        if ctx.index in self._done:
            return  # a resumed run repeating the hook must not count the task twice
        fisher = self.estimate_fisher(ctx)
        anchor = {n: p.detach().clone() for n, p in ctx.model.named_parameters() if n in fisher}
        if self.cfg.online:
            gamma = float(self.cfg.gamma)
            merged = {n: gamma * f for n, f in self.fisher.items()}
            for n, f in fisher.items():
                merged[n] = merged[n] + f if n in merged else f
            self.fisher = merged
            self.anchor = {**self.anchor, **anchor}
        else:
            self.tasks.append((fisher, anchor))
            self.fisher, self.anchor = fisher, anchor
        self._done.append(ctx.index)

    # --- penalty -------------------------------------------------------------------------------
    def _pairs(self) -> list[tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]]:
        if self.cfg.online:
            return [(self.fisher, self.anchor)] if self.fisher else []
        return self.tasks

    def penalty_of(self, model: nn.Module) -> torch.Tensor | None:
        """``lam · Σ F (θ − θ*)²`` over ``model``'s trainable parameters (None: nothing stored)."""
        terms = []
        for fisher, anchor in self._pairs():
            for n, p in model.named_parameters():
                if p.requires_grad and n in fisher:
                    f, a = fisher[n], anchor[n]
                    if f.device != p.device or a.device != p.device:  # once, after a load
                        f = fisher[n] = f.to(p.device)
                        a = anchor[n] = a.to(p.device)
                    terms.append((f * (p - a) ** 2).sum())
        if not terms:
            return None
        return float(self.cfg.lam) * torch.stack(terms).sum()

    def penalty(self, ctx: TaskContext, batch: TensorDictBase, losses: TensorDictBase) -> dict[str, torch.Tensor]:
        value = self.penalty_of(ctx.model)
        return {} if value is None else {"loss_ewc": value}

    # --- state and cost ------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        def cpu(d):
            return {n: t.detach().cpu().clone() for n, t in d.items()}

        return {
            "fisher": cpu(self.fisher),
            "anchor": cpu(self.anchor),
            "tasks": [(cpu(f), cpu(a)) for f, a in self.tasks],
            "done": list(self._done),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.fisher = dict(state["fisher"])
        self.anchor = dict(state["anchor"])
        self.tasks = [(dict(f), dict(a)) for f, a in state["tasks"]]
        self._done = [int(i) for i in state["done"]]

    def cost(self) -> dict[str, Any]:
        """``extra_memory_bytes``: the stored Fishers and ``θ*``."""
        dicts = [self.fisher, self.anchor] if self.cfg.online else [d for pair in self.tasks for d in pair]
        nbytes = sum(t.numel() * t.element_size() for d in dicts for t in d.values())
        return {"extra_frames": 0, "extra_memory_bytes": nbytes,
                "fisher_frames": len(self._done) * self.cfg.fisher_batches * self.cfg.batch_size}
