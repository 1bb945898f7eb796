"""Learning without forgetting (``lwf``; Li & Hoiem 2016): distil the previous model's plan.

From the second task on, :meth:`LwF.before_task` freezes a copy of the model as it was after
the previous task (the teacher: eval mode, no gradients, auxiliary heads off), and every batch
adds

    ``loss_lwf = alpha · (T² · KL(softmax(z_teacher / T) ‖ softmax(z_student / T))
                          + waypoint_coef · SmoothL1(waypoints_student, waypoints_teacher))``

over the target-speed logits ``z`` and the waypoints (metres, SmoothL1 with β = 1), on the
current task's frames (Avalanche's defaults ``alpha = 1``, ``T = 2``).

The student's outputs come from the loss's own forward pass: the strategy sets the loss
module's ``keep_outputs`` (:class:`~dell_rl.objectives.BaselineLoss`), which writes the
model outputs into the batch the trainer then hands to :meth:`penalty`; with a loss module that
cannot do that, the penalty runs the student once more. (Right after the copy the term is ~0,
not exactly 0: the gradient-free teacher may take PyTorch's fused transformer inference path.) The teacher is part of the state, so a
run resumed mid-task distils from the same teacher (not from the model that has moved since).

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from dell_rl.data import keys
    >>> from dell_rl.lifelong import TaskContext, make_strategy
    >>> from dell_rl.modules import BaselineModel, ModelConfig
    >>> from dell_rl.objectives import BaselineLoss
    >>> model = BaselineModel(ModelConfig.from_size("tiny", architecture="baseline"))
    >>> loss = BaselineLoss(model)
    >>> s = make_strategy("lwf")
    >>> s.setup(model)
    >>> _ = model.eval()  # the protocol's later tasks: backbone in eval mode (batch norm)
    >>> ctx = TaskContext(1, "TSign", None, model, loss, history=["EmgBrake"])
    >>> s.before_task(ctx)
    >>> batch = TensorDict({keys.OBS_BEV: torch.rand(2, 7, 64, 64),
    ...                     keys.OBS_OBJECTS: torch.zeros(2, 16, 10),
    ...                     keys.OBS_EGO: torch.zeros(2, len(keys.EGO_FEATURES))}, [2])
    >>> s.penalty(ctx, batch, None)["loss_lwf"].item() < 1e-5  # student == teacher
    True
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from torch.nn import functional as F

from dell_rl.data import keys
from dell_rl.lifelong.strategy import Strategy, StrategyConfig, TaskContext
from dell_rl.modules import BaselineModel

__all__ = ["LwF", "LwFConfig"]


@dataclass(frozen=True)
class LwFConfig(StrategyConfig):
    """Knobs of ``lwf``.

    Attributes:
        alpha: weight of the distillation term.
        temperature: softmax temperature ``T`` of the speed-logit KL (scaled by ``T²``).
        waypoint_coef: weight of the waypoint SmoothL1 inside the term.
    """

    alpha: float = 1.0
    temperature: float = 2.0
    waypoint_coef: float = 1.0

    def __post_init__(self) -> None:
        if float(self.temperature) <= 0:
            raise ValueError(f"temperature must be > 0, got {self.temperature}")
        if float(self.alpha) < 0 or float(self.waypoint_coef) < 0:
            raise ValueError("alpha and waypoint_coef must be >= 0")


def _frozen_copy(model: BaselineModel) -> BaselineModel:
    teacher = copy.deepcopy(model)
    teacher.eval()
    teacher.compute_aux = False
    for p in teacher.parameters():
        p.requires_grad_(False)
        p.grad = None
    return teacher


class LwF(Strategy):
    """Distillation from the model of the previous task (see the module docs).

    Attributes:
        teacher: the frozen previous model (None during the first task).
    """

    name: ClassVar[str] = "lwf"
    config_class: ClassVar[type] = LwFConfig
    cfg: LwFConfig

    def __init__(self, cfg: LwFConfig | None = None) -> None:
        super().__init__(cfg)
        self.teacher: BaselineModel | None = None
        self._teacher_task: int | None = None  # the task index the teacher distils into
        self._model: BaselineModel | None = None

    def setup(self, model: BaselineModel) -> None:
        self._model = model

    def before_task(self, ctx: TaskContext) -> None:
        self._keep_outputs(ctx)
        if ctx.index < 1:
            self.teacher, self._teacher_task = None, None
        elif self.teacher is None or self._teacher_task != ctx.index:
            self.teacher = _frozen_copy(ctx.model)
            self._teacher_task = ctx.index

    @staticmethod
    def _keep_outputs(ctx: TaskContext) -> None:
        if hasattr(ctx.loss, "keep_outputs"):
            ctx.loss.keep_outputs = True

    def process_batch(self, ctx: TaskContext, batch: TensorDictBase, step: int) -> TensorDictBase:
        self._keep_outputs(ctx)  # a resumed run skips before_task
        return batch

    def _student(self, ctx: TaskContext, batch: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        wp = batch.get(keys.MODEL_WAYPOINTS, None)
        logits = batch.get(keys.MODEL_TARGET_SPEED_LOGITS, None)
        if wp is not None and logits is not None and wp.requires_grad and torch.is_grad_enabled():
            return wp, logits
        model = ctx.model
        had_aux = model.compute_aux
        model.compute_aux = False
        try:
            out = model(batch.select(*model.in_keys, strict=True).clone(False))
        finally:
            model.compute_aux = had_aux
        return out.get(keys.MODEL_WAYPOINTS), out.get(keys.MODEL_TARGET_SPEED_LOGITS)

    def distillation(self, student_wp: torch.Tensor, student_logits: torch.Tensor,
                     teacher_wp: torch.Tensor, teacher_logits: torch.Tensor) -> torch.Tensor:
        """The ``loss_lwf`` value of the module docs."""
        t = float(self.cfg.temperature)
        s_logits = student_logits.reshape(-1, student_logits.shape[-1]).float()
        t_logits = teacher_logits.reshape(-1, teacher_logits.shape[-1]).float().to(s_logits.device)
        kl = F.kl_div(F.log_softmax(s_logits / t, -1), F.log_softmax(t_logits / t, -1),
                      reduction="batchmean", log_target=True)
        wp = F.smooth_l1_loss(student_wp.float(), teacher_wp.float().to(student_wp.device))
        return float(self.cfg.alpha) * (t * t * kl + float(self.cfg.waypoint_coef) * wp)

    def penalty(self, ctx: TaskContext, batch: TensorDictBase, losses: TensorDictBase) -> dict[str, torch.Tensor]:
        if self.teacher is None or (self.cfg.alpha == 0):
            return {}
        student_wp, student_logits = self._student(ctx, batch)
        with torch.no_grad():
            out = self.teacher(batch.select(*self.teacher.in_keys, strict=True).clone(False))
        return {"loss_lwf": self.distillation(
            student_wp, student_logits, out.get(keys.MODEL_WAYPOINTS).reshape(student_wp.shape),
            out.get(keys.MODEL_TARGET_SPEED_LOGITS),
        )}

    # --- state and cost ------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        if self.teacher is None:
            return {"teacher": None, "teacher_task": None}
        return {
            "teacher": {k: v.detach().cpu().clone() for k, v in self.teacher.state_dict().items()},
            "teacher_task": self._teacher_task,
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if state.get("teacher") is None:
            self.teacher, self._teacher_task = None, None
            return
        if self._model is None:
            raise RuntimeError("lwf: call setup(model) before load_state_dict")
        teacher = _frozen_copy(self._model)
        teacher.load_state_dict(state["teacher"])
        self.teacher, self._teacher_task = teacher, int(state["teacher_task"])

    def cost(self) -> dict[str, Any]:
        """``extra_memory_bytes``: the teacher's parameters and buffers."""
        if self.teacher is None:
            return {"extra_frames": 0, "extra_memory_bytes": 0}
        nbytes = sum(t.numel() * t.element_size() for t in self.teacher.state_dict().values())
        return {"extra_frames": 0, "extra_memory_bytes": nbytes}
