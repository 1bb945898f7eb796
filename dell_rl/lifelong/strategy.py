"""The interface every lifelong strategy implements, and the context the trainer hands it.

A :class:`Strategy` changes how the trainer learns a stream of tasks through hooks called at
fixed points of the loop (:mod:`dell_rl.trainers.trainer`)::

    setup(model)                                   once, after the model is built
    for each task:
        before_task(ctx)
        stages = plan_task(ctx, stages)            e.g. PackNet appends a prune-and-retrain stage
        for each stage:
            before_stage(ctx, stage)
            for each epoch:
                for each batch:
                    batch = process_batch(ctx, batch)          ER mixes in its memory
                    losses = loss(batch) | penalty(ctx, batch)  EWC, LwF add ``loss_*`` terms
                    backward; after_backward(ctx)               PackNet masks gradients
                    optimizer step
                after_epoch(ctx, stage, epoch)
        after_task(ctx)                            ER fills its memory, EWC its Fisher, ...
    eval_policy(model)                             the policy closed-loop evaluation drives

Every hook has a do-nothing default, so :class:`Finetune` is the plain base class. A strategy
keeps its state in :meth:`state_dict` (tensors and JSON-able values) so checkpoints restore it.

Strategies also choose the model: :attr:`Strategy.architecture` (``"baseline"`` or ``"dell"``)
and :attr:`Strategy.model_overrides` (the ablation switches of
:class:`~dell_rl.modules.ModelConfig`).

Example:
    >>> from dell_rl.lifelong import make_strategy, available_strategies
    >>> make_strategy("finetune").architecture
    'baseline'
    >>> make_strategy("dell-no-ffem").model_overrides
    {'ffem': False}
    >>> make_strategy("ewc", {"lam": 10.0}).cfg.lam
    10.0
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from torch import nn

from dell_rl.modules import BaselineModel, DrivingPolicy

__all__ = [
    "Stage",
    "Strategy",
    "StrategyConfig",
    "TaskContext",
    "available_strategies",
    "make_strategy",
    "parse_strategies",
    "register_strategy",
    "strategy_config_from_dict",
]


@dataclass(frozen=True)
class Stage:
    """One training stage of a task.

    Attributes:
        name: ``"aux"`` (task 1, auxiliary losses only), ``"main"``, or a strategy's own
            (``"packnet-retrain"``).
        epochs: passes over the task's frames.
        aux_only: train with the auxiliary losses only (the paper's first stage).
        train_backbone: whether the perception part trains (task 1) or is frozen (tasks 2..N).
    """

    name: str
    epochs: int
    aux_only: bool = False
    train_backbone: bool = True


@dataclass
class TaskContext:
    """What a hook may look at while the trainer learns one task.

    Attributes:
        index: position of the task in the stream (0-based).
        ability: the ability learned (``"joint"`` for joint training over all of them).
        data: the task's frames: ``len(data)`` and ``data[index_tensor]`` (a
            :class:`~dell_rl.data.storage.TaskStorage`, or :class:`~dell_rl.data.stream.ConcatFrames`
            for joint training).
        model: the model being trained.
        loss: the loss module (its ``model_params`` are the model's parameters).
        seed: the run's seed; strategies derive their own generators from it.
        device: where the model lives.
        history: the abilities learned before this one, in order.
        state: free room for the trainer's bookkeeping (strategies must not rely on it).
        rank, world_size: this process's place under torchrun (0 of 1 otherwise): a strategy
            that draws frames itself (ER's memory) draws its share of a global draw; the
            trainer shards the task's batches, all-reduces gradients (the penalty's included)
            and gives every rank rank 0's strategy state after each task.
    """

    index: int
    ability: str
    data: Any
    model: BaselineModel
    loss: nn.Module
    seed: int = 0
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    history: list[str] = field(default_factory=list)
    state: dict = field(default_factory=dict)
    rank: int = 0
    world_size: int = 1

    def generator(self, *salt: int) -> torch.Generator:
        """A torch generator seeded by ``(seed, task index, *salt)``: the same every run."""
        g = torch.Generator()
        value = self.seed
        for s in (self.index, *salt):
            value = (value * 1_000_003 + int(s) + 1) % (2**63 - 1)
        g.manual_seed(value)
        return g


@dataclass(frozen=True)
class StrategyConfig:
    """A strategy's own knobs (the ``strategies.<name>:`` section of a study config)."""


class Strategy:
    """Base class (and the ``finetune`` strategy): every hook does nothing.

    Args:
        cfg: the strategy's config (a :attr:`config_class` instance), default values if None.
    """

    name: ClassVar[str] = "finetune"
    #: the model this strategy trains
    architecture: ClassVar[str] = "baseline"
    #: ablation switches applied on top of the study's model config
    model_overrides: ClassVar[dict[str, Any]] = {}
    #: trains on every task's data at once (one stage, one evaluation): the upper bound
    joint: ClassVar[bool] = False
    config_class: ClassVar[type] = StrategyConfig

    def __init__(self, cfg: StrategyConfig | None = None) -> None:
        self.cfg = cfg if cfg is not None else self.config_class()
        if not isinstance(self.cfg, self.config_class):
            raise TypeError(f"{self.name} takes a {self.config_class.__name__}, got {type(cfg).__name__}")

    # --- hooks ---------------------------------------------------------------------------------
    def setup(self, model: BaselineModel) -> None:
        """Called once after the model is built (and before a checkpoint is loaded)."""

    def before_task(self, ctx: TaskContext) -> None:
        """Called before the first stage of a task."""

    def plan_task(self, ctx: TaskContext, stages: list[Stage]) -> list[Stage]:
        """The stages to run for this task (default: the protocol's, unchanged)."""
        return stages

    def before_stage(self, ctx: TaskContext, stage: Stage) -> None:
        """Called before the first epoch of a stage (and again when a stage resumes)."""

    def process_batch(self, ctx: TaskContext, batch: TensorDictBase, step: int) -> TensorDictBase:
        """The batch the loss sees; ``step`` counts optimizer steps within the task.

        It may append frames (experience replay) but keeps the sampled ones first and in order:
        in a frozen-backbone stage the trainer puts their precomputed features back on those
        rows (``train.frozen_features``) and perceives the appended ones."""
        return batch

    def penalty(self, ctx: TaskContext, batch: TensorDictBase, losses: TensorDictBase) -> dict[str, torch.Tensor]:
        """Extra ``loss_*`` terms added before backward (a regulariser, a distillation)."""
        return {}

    def after_backward(self, ctx: TaskContext) -> None:
        """Called between ``backward()`` and the optimizer step (gradient surgery)."""

    def after_epoch(self, ctx: TaskContext, stage: Stage, epoch: int) -> None:
        """Called after every epoch of every stage."""

    def after_task(self, ctx: TaskContext) -> None:
        """Called after the last stage of a task, before its evaluation."""

    # --- evaluation ------------------------------------------------------------------------------
    def eval_policy(self, model: BaselineModel) -> Callable:
        """The closed-loop policy of the current model (default: :class:`DrivingPolicy`)."""
        return DrivingPolicy(model)

    # --- state and cost ------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if state:
            raise ValueError(f"strategy {self.name!r} keeps no state, got keys {sorted(state)}")

    def cost(self) -> dict[str, Any]:
        """What the strategy costs beyond fine-tuning: ``extra_frames`` (data it replays or
        keeps), ``extra_memory_bytes`` (tensors it holds), and anything else worth reporting."""
        return {"extra_frames": 0, "extra_memory_bytes": 0}

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.cfg})"


# --- registry ---------------------------------------------------------------------------------
_REGISTRY: dict[str, Callable[[StrategyConfig | None], Strategy]] = {}
_CONFIGS: dict[str, type] = {}


def register_strategy(name: str, cls: type, **class_attrs: Any) -> None:
    """Register ``cls`` under ``name``; ``class_attrs`` make a named variant (an ablation)."""
    if name in _REGISTRY:
        raise ValueError(f"strategy {name!r} is registered twice")
    if class_attrs:
        cls = type(cls.__name__, (cls,), {"name": name, **class_attrs})
    elif cls.name != name:
        cls = type(cls.__name__, (cls,), {"name": name})
    _REGISTRY[name] = cls
    _CONFIGS[name] = cls.config_class


def available_strategies() -> list[str]:
    """Registered strategy names, in registration order."""
    return list(_REGISTRY)


def strategy_config_from_dict(name: str, values: Mapping[str, Any] | None) -> StrategyConfig:
    """The typed config of strategy ``name`` from a mapping; unknown keys are rejected."""
    cls = _config_class(name)
    values = dict(values or {})
    valid = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(k for k in values if k not in valid)
    if unknown:
        raise ValueError(
            f"unknown key(s) in strategies.{name}: {', '.join(unknown)}; "
            f"valid keys: {', '.join(valid) or '(none)'}"
        )
    return cls(**values)


def _config_class(name: str) -> type:
    if name not in _CONFIGS:
        raise ValueError(f"unknown strategy {name!r}; choose one of {', '.join(available_strategies())}")
    return _CONFIGS[name]


def make_strategy(name: str, cfg: Mapping[str, Any] | StrategyConfig | None = None) -> Strategy:
    """The strategy registered under ``name`` with its config (a mapping or a config object)."""
    _config_class(name)
    if not isinstance(cfg, StrategyConfig):
        cfg = strategy_config_from_dict(name, cfg)
    return _REGISTRY[name](cfg)


def parse_strategies(text: str | Sequence[str]) -> list[str]:
    """``"finetune,er"`` or a list → validated names (unknown ones raise, listing the valid)."""
    names = [n.strip() for n in (text.split(",") if isinstance(text, str) else text) if n.strip()]
    if not names:
        raise ValueError(f"no strategy given; choose from {', '.join(available_strategies())}")
    for n in names:
        _config_class(n)
    return names
