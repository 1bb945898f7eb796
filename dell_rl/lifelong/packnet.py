"""PackNet (``packnet``): per-task weight masks over the planning head (Mallya & Lazebnik, 2018).

After the protocol's stages of task ``t`` PackNet prunes, in each weight tensor, the
``prune_fraction`` of the still-free weights with the smallest ``|w|`` (set to zero, left free
for later tasks), gives the rest to task ``t`` and retrains for ``post_prune_epochs`` epochs
(the appended ``"packnet-retrain"`` stage) with only task ``t``'s weights moving. Weights owned
by earlier tasks never change again.

What is masked: the parameters of :meth:`~dell_rl.modules.BaselineModel.head_parameters` (the
planning part). The backbone (``backbone_modules()``) is not pruned: the lifelong protocol
trains it on task 1 only and freezes it afterwards, so it belongs to task 1 entirely and every
task uses it. Weight tensors (``ndim >= 2``) are pruned as above; 1-D parameters (biases,
norms) are not pruned: task 1 trains them and owns them all, later tasks leave them frozen.

Frozen weights stay bit-identical: :meth:`after_backward` zeroes their gradients, and because
an optimizer can still move a weight with zero gradient (AdamW's decoupled weight decay), their
values are restored from a snapshot before every forward pass (:meth:`process_batch`), after
every epoch and before every stage. During the retrain stage the pruned weights are held at 0.

Evaluation assumes **task identity at test time** (as PackNet does): the policy of
:meth:`eval_policy` reads each frame's ``task`` id and drives with the weights of the tasks
learned up to that ability's place in the stream (weights of later tasks zeroed). For an ability
not learned yet (or the latest one) it uses every weight learned so far.

Example:
    >>> from dell_rl.lifelong import make_strategy
    >>> from dell_rl.modules import BaselineModel, ModelConfig
    >>> model = BaselineModel(ModelConfig.from_size("tiny", architecture="baseline"))
    >>> s = make_strategy("packnet", {"prune_fraction": 0.75})
    >>> s.setup(model)
    >>> [st.name for st in s.plan_task(None, [])]
    ['packnet-retrain']
    >>> s.prune(0)
    >>> w = model.waypoint_head.mlp[0].weight
    >>> float((w == 0).float().mean()), float((s.owners["waypoint_head.mlp.0.weight"] == 0).float().mean())
    (0.75, 0.25)
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase

from dell_rl.control import WaypointController
from dell_rl.data import keys
from dell_rl.lifelong.strategy import Stage, Strategy, StrategyConfig, TaskContext
from dell_rl.modules import BaselineModel, DrivingPolicy

__all__ = ["RETRAIN_STAGE", "PackNet", "PackNetConfig", "PackNetPolicy"]

#: name of the stage PackNet appends to every task
RETRAIN_STAGE = "packnet-retrain"
_FREE = -1
_MAX_TASKS = 127  # owners are int8


@dataclass(frozen=True)
class PackNetConfig(StrategyConfig):
    """Knobs of ``packnet``.

    Attributes:
        prune_fraction: share of each weight tensor's still-free weights pruned after a task
            (Avalanche's default 0.5).
        post_prune_epochs: epochs of the retrain stage after pruning.
    """

    prune_fraction: float = 0.5
    post_prune_epochs: int = 1

    def __post_init__(self) -> None:
        if not 0.0 <= float(self.prune_fraction) < 1.0:
            raise ValueError(f"prune_fraction must be in [0, 1), got {self.prune_fraction}")
        if int(self.post_prune_epochs) < 0:
            raise ValueError(f"post_prune_epochs must be >= 0, got {self.post_prune_epochs}")


def _head_names(model: BaselineModel) -> list[str]:
    ids = {id(p) for p in model.head_parameters()}
    return [n for n, p in model.named_parameters() if id(p) in ids]


class PackNet(Strategy):
    """Prune, retrain, freeze per task; task-aware evaluation (see the module docs).

    Attributes:
        owners: parameter name → int8 tensor of its shape: ``-1`` free, ``t`` owned by the task
            at stream index ``t``.
    """

    name: ClassVar[str] = "packnet"
    config_class: ClassVar[type] = PackNetConfig
    cfg: PackNetConfig

    def __init__(self, cfg: PackNetConfig | None = None) -> None:
        super().__init__(cfg)
        self.owners: dict[str, torch.Tensor] = {}
        self._values: dict[str, torch.Tensor] = {}  # snapshot the frozen weights are restored to
        self._params: dict[str, torch.nn.Parameter] = {}
        self._fixed: dict[str, torch.Tensor] = {}  # current phase: entries that must not move
        self._pruned: list[int] = []
        self._abilities: list[str] = []
        self._task: int | None = None
        self._retrain = False  # phase of the current task: after its pruning

    # --- masks ---------------------------------------------------------------------------------
    def setup(self, model: BaselineModel) -> None:
        self._model = model
        named = dict(model.named_parameters())
        self._params = {n: named[n] for n in _head_names(model)}
        self.owners = {n: torch.full(p.shape, _FREE, dtype=torch.int8, device=p.device)
                       for n, p in self._params.items()}
        self._snapshot()
        self._fixed = {}

    def _snapshot(self) -> None:
        self._values = {n: p.detach().clone() for n, p in self._params.items()}

    def _set_phase(self, retrain: bool) -> None:
        t = self._task
        self._retrain = bool(retrain)
        self._fixed = {}
        if t is None:
            return
        for n, own in self.owners.items():
            fixed = own != t if retrain else own != _FREE
            if bool(fixed.any()):
                self._fixed[n] = fixed

    @torch.no_grad()
    def restore(self) -> None:
        """Put the frozen entries back to their snapshot values (undoes weight decay)."""
        for n, fixed in self._fixed.items():
            p = self._params[n]
            p.copy_(torch.where(fixed, self._values[n], p))

    @torch.no_grad()
    def prune(self, task: int) -> None:
        """Prune the free weights for stream index ``task`` and give the survivors to it."""
        if task in self._pruned:
            return
        if task >= _MAX_TASKS:
            raise ValueError(f"packnet keeps owners as int8: at most {_MAX_TASKS} tasks")
        f = float(self.cfg.prune_fraction)
        for n, p in self._params.items():
            own = self.owners[n]
            free = own == _FREE
            if p.ndim < 2:
                own[free] = task
                continue
            idx = free.reshape(-1).nonzero().squeeze(1)
            k = int(round(f * idx.numel()))
            order = torch.argsort(p.detach().reshape(-1)[idx].abs(), stable=True)
            pruned, kept = idx[order[:k]], idx[order[k:]]
            p.view(-1)[pruned] = 0.0
            own.view(-1)[kept] = task
        self._pruned.append(task)
        self._snapshot()

    # --- hooks ---------------------------------------------------------------------------------
    def before_task(self, ctx: TaskContext) -> None:
        if not self._params:
            self.setup(ctx.model)
        self._task = ctx.index
        self._abilities = [*ctx.history, ctx.ability]
        self._set_phase(retrain=ctx.index in self._pruned)
        self.restore()

    def plan_task(self, ctx: TaskContext, stages: list[Stage]) -> list[Stage]:
        return [*stages, Stage(RETRAIN_STAGE, int(self.cfg.post_prune_epochs), train_backbone=False)]

    def before_stage(self, ctx: TaskContext, stage: Stage) -> None:
        self.restore()
        retrain = stage.name == RETRAIN_STAGE
        if retrain:
            self.prune(ctx.index)
        self._set_phase(retrain)
        self.restore()

    def process_batch(self, ctx: TaskContext, batch: TensorDictBase, step: int) -> TensorDictBase:
        if self._task != ctx.index:  # a driver that skipped before_task
            self.before_task(ctx)
        self.restore()
        return batch

    @torch.no_grad()
    def after_backward(self, ctx: TaskContext) -> None:
        for n, fixed in self._fixed.items():
            grad = self._params[n].grad
            if grad is not None:
                grad.masked_fill_(fixed, 0.0)

    def after_epoch(self, ctx: TaskContext, stage: Stage, epoch: int) -> None:
        self.restore()

    def after_task(self, ctx: TaskContext) -> None:
        self.restore()
        self.prune(ctx.index)  # no-op after a retrain stage; prunes if that stage was skipped
        self._snapshot()
        self._task = ctx.index
        self._set_phase(retrain=True)  # between tasks nothing moves but task t's weights

    # --- evaluation ----------------------------------------------------------------------------
    def eval_policy(self, model: BaselineModel) -> Callable:
        """A :class:`PackNetPolicy` over a copy of ``model`` (the task-identity assumption)."""
        names = _head_names(model)
        if self.owners and sorted(names) != sorted(self.owners):
            raise ValueError("packnet: the model's head parameters do not match the masks")
        return PackNetPolicy(model, self.owners, self._abilities[: len(self._pruned)])

    # --- state and cost ------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "owners": {n: o.cpu().clone() for n, o in self.owners.items()},
            "values": {n: v.cpu().clone() for n, v in self._values.items()},
            "pruned": list(self._pruned),
            "abilities": list(self._abilities),
            "task": self._task,
            "retrain": self._retrain,
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if not self._params:
            raise RuntimeError("packnet: call setup(model) before load_state_dict")
        if sorted(state["owners"]) != sorted(self._params):
            raise ValueError("packnet: the checkpoint's masks do not match the model's head parameters")
        self.owners = {n: state["owners"][n].to(p.device, torch.int8).clone() for n, p in self._params.items()}
        self._values = {n: state["values"][n].to(p.device, p.dtype).clone() for n, p in self._params.items()}
        self._pruned = [int(t) for t in state["pruned"]]
        self._abilities = list(state["abilities"])
        self._task = state["task"]
        self._set_phase(bool(state["retrain"]))  # a resumed stage gets no before_stage

    def cost(self) -> dict[str, Any]:
        """``extra_memory_bytes``: the owner masks plus the snapshot of the masked weights
        (``mask_bytes``, ``snapshot_bytes``); ``free_fraction`` of the masked weights left."""
        mask = sum(o.numel() * o.element_size() for o in self.owners.values())
        snap = sum(v.numel() * v.element_size() for v in self._values.values())
        total = sum(o.numel() for o in self.owners.values())
        free = sum(int((o == _FREE).sum()) for o in self.owners.values())
        return {
            "extra_frames": 0,
            "extra_memory_bytes": mask + snap,
            "mask_bytes": mask,
            "snapshot_bytes": snap,
            "masked_parameters": total,
            "free_fraction": free / total if total else 0.0,
            "tasks_packed": len(self._pruned),
        }


class PackNetPolicy(DrivingPolicy):
    """:class:`~dell_rl.modules.DrivingPolicy` over a copy of the model that switches weight
    masks by the frame's ``task`` id.

    Args:
        model: the trained model (deep-copied; the original is never modified).
        owners: PackNet's owner masks (parameter name → int8 tensor).
        abilities: the abilities packed so far, in stream order (stream index = position).
        controller: as for :class:`~dell_rl.modules.DrivingPolicy`.

    A frame of an ability at stream index ``s`` of ``abilities`` (not the last) is driven with
    the weights owned by tasks ``0..s``; any other ability uses the full weights. The applied
    mask is cached: weights are copied only when the level changes between calls.
    """

    def __init__(self, model: BaselineModel, owners: Mapping[str, torch.Tensor],
                 abilities: list[str], controller: WaypointController | None = None) -> None:
        super().__init__(copy.deepcopy(model), controller)
        named = dict(self.model.named_parameters())
        self._masked = {n: named[n] for n in owners}
        self._full = {n: p.detach().clone() for n, p in self._masked.items()}
        self._owners = {n: o.detach().clone().to(self._full[n].device) for n, o in owners.items()}
        self.abilities = list(abilities)
        self._levels = {keys.task_id(a): i for i, a in enumerate(self.abilities)}
        self._applied: int | None = None  # None: full weights
        if keys.TASK not in self.in_keys:
            self.in_keys = [*self.in_keys, keys.TASK]

    def level(self, task: int) -> int | None:
        """Stream index whose weights drive ``task`` (``None``: every weight)."""
        s = self._levels.get(int(task))
        return None if s is None or s >= len(self.abilities) - 1 else s

    @torch.no_grad()
    def apply(self, level: int | None) -> None:
        """Load the weights of tasks ``0..level`` (``None``: all); a no-op when already loaded."""
        if level == self._applied:
            return
        for n, p in self._masked.items():
            full = self._full[n].to(p.device)  # the policy may have been moved (policy.to)
            if level is None:
                p.copy_(full)
            else:
                own = self._owners[n].to(p.device)
                keep = (own != _FREE) & (own <= level)
                p.copy_(torch.where(keep, full, torch.zeros_like(p)))
        self._applied = level

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        task = tensordict.get(keys.TASK, None)
        if task is None:
            raise KeyError(
                f"the PackNet policy needs the frame's {keys.TASK!r} id (PackNet assumes the task "
                "identity is known at test time)"
            )
        task = torch.as_tensor(task).reshape(-1)
        levels = [self.level(t) for t in task.tolist()]
        if len(set(levels)) <= 1 or tensordict.batch_dims == 0:
            self.apply(levels[0] if levels else None)
            return super().forward(tensordict)
        # a batch mixing tasks: one pass per level, then scatter back
        flat = tensordict.reshape(-1)
        pieces, order = [], []
        for level in dict.fromkeys(levels):
            idx = torch.tensor([i for i, lv in enumerate(levels) if lv == level])
            self.apply(level)
            pieces.append(super().forward(flat[idx].clone(False)).select(*self.out_keys))
            order.append(idx)
        merged = torch.cat(pieces)[torch.argsort(torch.cat(order))]
        for key in self.out_keys:
            val = merged.get(key)
            tensordict.set(key, val.reshape(*tensordict.batch_size, *val.shape[1:]))
        return tensordict
