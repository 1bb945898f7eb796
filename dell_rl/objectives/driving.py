"""The training losses of the driving models, in torchrl's ``LossModule`` style.

* :class:`DeLLLoss`: ``L = L_sem + L_det + L_traj + L_speed`` (paper eq. 6–9), with the
  anchor trajectory loss of :func:`~dell_rl.objectives.trajectory.anchor_trajectory_loss`
  (when the model's evolutionary decoder is switched off, ``L_traj`` is the baseline's L1).
* :class:`BaselineLoss`: L1 on the waypoints plus the same semantic, detection and speed terms
  (a multi-path waypoint head, ``model.waypoint_modes > 1``, gets
  :func:`~dell_rl.objectives.trajectory.multi_path_loss` instead, with the diagnostics
  ``traj_best`` and ``traj_select``).

The output TensorDict holds the four terms ``loss_sem``, ``loss_det``, ``loss_traj``,
``loss_speed`` (each multiplied by its coefficient; summing every ``loss_*`` entry, as torchrl's
trainers do, gives ``L``) and detached diagnostics that do *not* start with ``loss``, so they
are never summed twice: ``det_heatmap``, ``det_offset``, ``det_size``, ``det_yaw``,
``traj_prob``, ``traj_best``, ``traj_weighted`` (DeLL), ``ade`` (waypoint ADE, m) and
``speed_mae`` (mean absolute error of the probability-weighted target speed, m/s). A DeLL model
with ``model.waypoint_aux`` adds its auxiliary waypoint head's loss to ``loss_traj`` (the
diagnostics ``traj_aux_best`` and ``traj_aux_select``, or ``traj_aux`` for a one-path head).

The paper's first stage trains with the auxiliary losses only: set ``traj_coef`` and
``speed_coef`` to 0 (those terms are then not computed) or use ``aux_only=True``.

With ``keep_outputs=True`` (or the attribute set later) the loss also writes the model's
outputs (``model/waypoints``, ``model/target_speed_logits``, ...) into the *input* tensordict,
with their autograd graph, so a distillation term (:class:`~dell_rl.lifelong.lwf.LwF`) can use
the student's outputs without a second forward pass.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torch.nn import functional as F
from torchrl.objectives.common import LossModule

from dell_rl.data import keys
from dell_rl.modules import BaselineModel, DeLLModel, outputs, semantic_grid_size
from dell_rl.objectives.aux import centernet_targets, detection_loss, semantic_loss, speed_loss
from dell_rl.objectives.trajectory import (
    anchor_trajectory_loss,
    average_displacement_error,
    multi_path_loss,
)

__all__ = ["BaselineLoss", "DeLLLoss", "total_loss"]


def total_loss(losses: TensorDictBase) -> torch.Tensor:
    """Sum of the ``loss_*`` entries of a loss output (what the optimizer minimises)."""
    terms = [v for k, v in losses.items() if isinstance(k, str) and k.startswith("loss")]
    return torch.stack(terms).sum()


#: a label that asks to slow down by more than this (m/s below the ego speed, i.e. 2 m/s² at
#: the controller's gain) marks a braking frame for ``brake_weight``
BRAKE_LABEL_MS = 1.0
#: an ego slower than this (m/s) whose label asks for at least this much more marks a start
#: frame for ``start_weight``
START_LABEL_MS = 0.5


def speed_change_weights(target_speed: torch.Tensor, ego_speed: torch.Tensor, brake_weight: float,
                         start_weight: float = 0.0) -> torch.Tensor:
    """Per-frame weights ``[B]`` of the speed loss: ``1 + brake_weight`` where the expert's
    target is more than :data:`BRAKE_LABEL_MS` below the ego speed, ``1 + start_weight`` where
    the ego stands (below :data:`START_LABEL_MS`) and the target moves it off, 1 elsewhere.

    Braking frames are a few percent of the data and their labels the extreme ones, so an
    unweighted cross-entropy learns to brake too gently (TransFuser++ weights its brake class
    for the same reason); the closed loop then arrives at a stop line too fast. Start frames
    are rarer still, and at a standstill the ego speed predicts "stay" almost always: the
    inertia failure of behaviour cloning (Codevilla et al. 2019), a policy that waits at a
    give-way line after the gap it should take has opened.

    Example:
        >>> import torch
        >>> from dell_rl.objectives.driving import speed_change_weights
        >>> speed_change_weights(torch.tensor([2.0, 8.0, 1.0]), torch.tensor([6.0, 8.0, 0.0]), 4.0, 2.0).tolist()
        [5.0, 1.0, 3.0]
    """
    target = target_speed.float().reshape(ego_speed.shape)
    ego = ego_speed.float()
    braking = (target < ego - BRAKE_LABEL_MS).float()
    starting = ((ego < START_LABEL_MS) & (target >= ego + START_LABEL_MS)).float()
    return 1.0 + brake_weight * braking + start_weight * starting


class _DrivingLoss(LossModule):
    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (defaults: :mod:`dell_rl.data.keys`).

        Attributes:
            waypoints: expert waypoints ``[10, 2]``. Defaults to ``("expert", "waypoints")``.
            target_speed: expert target speed in m/s ``[]`` or ``[1]``.
                Defaults to ``("expert", "target_speed")``.
            bev_semantic: BEV semantic labels. Defaults to ``("aux", "bev_semantic")``.
            boxes: agent boxes ``[M, 7]``. Defaults to ``("aux", "boxes")``.
            boxes_mask: valid boxes ``[M]``. Defaults to ``("aux", "boxes_mask")``.
        """

        waypoints: NestedKey = keys.EXPERT_WAYPOINTS
        target_speed: NestedKey = keys.EXPERT_TARGET_SPEED
        bev_semantic: NestedKey = keys.AUX_BEV_SEMANTIC
        boxes: NestedKey = keys.AUX_BOXES
        boxes_mask: NestedKey = keys.AUX_BOXES_MASK

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_sem", "loss_det", "loss_traj", "loss_speed"]
    model: BaselineModel
    model_params: TensorDictParams
    target_model_params: TensorDictParams

    def __init__(
        self,
        model: BaselineModel,
        *,
        sem_coef: float = 1.0,
        det_coef: float = 1.0,
        traj_coef: float = 1.0,
        speed_coef: float = 1.0,
        aux_only: bool = False,
        keep_outputs: bool = False,
        brake_weight: float = 0.0,
        start_weight: float = 0.0,
    ) -> None:
        if not isinstance(model, BaselineModel):
            raise TypeError(
                f"{type(self).__name__} needs a dell_rl.modules BaselineModel/DeLLModel, got "
                f"{type(model).__name__}"
            )
        super().__init__()
        self._in_keys = None
        self.spec = model.spec
        self.grid = semantic_grid_size(model.spec)
        self.convert_to_functional(model, "model")
        self.sem_coef, self.det_coef = float(sem_coef), float(det_coef)
        self.traj_coef = 0.0 if aux_only else float(traj_coef)
        self.speed_coef = 0.0 if aux_only else float(speed_coef)
        #: write the model's outputs into the input tensordict (see the module docs)
        self.keep_outputs = bool(keep_outputs)
        if brake_weight < 0 or start_weight < 0:
            raise ValueError(f"brake_weight and start_weight must be >= 0, got {brake_weight}, {start_weight}")
        #: extra weights of the braking and the start frames in the speed loss (see
        #: :func:`speed_change_weights`)
        self.brake_weight = float(brake_weight)
        self.start_weight = float(start_weight)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def _set_in_keys(self):
        t = self.tensor_keys
        self._in_keys = list(dict.fromkeys([
            *self.model.in_keys, t.waypoints, t.target_speed, t.bev_semantic, t.boxes,
            t.boxes_mask,
        ]))

    def set_keys(self, **kwargs) -> None:
        super().set_keys(**kwargs)
        self._in_keys = None

    @property
    def in_keys(self):
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values):
        self._in_keys = values

    @staticmethod
    def _need(td: TensorDictBase, key: NestedKey) -> torch.Tensor:
        val = td.get(key, None)
        if val is None:
            raise KeyError(
                f"the loss needs {key!r} in the batch; store it, or point the loss at your key "
                f"with loss.set_keys(...) (accepted: {', '.join(_DrivingLoss._AcceptedKeys.__annotations__)})"
            )
        return val

    def _traj_terms(self, td: TensorDictBase, target: torch.Tensor) -> tuple[torch.Tensor, dict]:
        return self._waypoint_head_terms(td, target, outputs.MODEL_WAYPOINT_MODES,
                                         outputs.MODEL_WAYPOINT_MODE_LOGITS,
                                         outputs.MODEL_WAYPOINT_ANCHORS, "traj")

    def _waypoint_head_terms(self, td: TensorDictBase, target: torch.Tensor, modes_key, logits_key,
                             anchors_key, prefix: str) -> tuple[torch.Tensor, dict]:
        """The waypoint head's loss: L1 of its one path, or :func:`multi_path_loss` of its paths
        under ``modes_key`` (scores ``logits_key``, route-frame anchors ``anchors_key``)."""
        paths = td.get(modes_key, None)
        logits = td.get(logits_key, None)
        if paths is None or logits is None:
            path = td.get(keys.MODEL_WAYPOINTS) if paths is None else paths[:, 0]
            loss = F.l1_loss(path, target)
            return loss, ({} if paths is None else {prefix: loss})
        anchors = td.get(anchors_key, None)
        terms = multi_path_loss(paths, logits, target,
                                self.model.waypoint_head.anchors if anchors is None else anchors)
        return sum(terms.values()), {f"{prefix}_{k}": v for k, v in terms.items()}

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Run the model on ``tensordict`` and return the loss terms (see the module docs)."""
        td = tensordict.copy()
        if td.batch_dims != 1:
            td = td.reshape(-1)
        t = self.tensor_keys
        with self.model_params.to_module(self.model):
            td = self.model(td)
        if self.keep_outputs:
            kept = td.select(*self.model.out_keys, strict=False)
            tensordict.update(kept.reshape(tensordict.batch_size))
        out = {}
        aux_on = self.model.compute_aux
        if self.sem_coef or self.det_coef:
            if not aux_on:
                raise RuntimeError(
                    "the model's compute_aux is off but the loss has auxiliary terms; "
                    "set model.compute_aux = True or sem_coef = det_coef = 0"
                )
        if self.sem_coef:
            out["loss_sem"] = self.sem_coef * semantic_loss(
                td.get(outputs.MODEL_BEV_SEMANTIC_LOGITS), self._need(td, t.bev_semantic)
            )
        if self.det_coef:
            targets = centernet_targets(self._need(td, t.boxes).float(), self._need(td, t.boxes_mask), self.spec,
                                        self.grid)
            det = detection_loss(
                td.get(outputs.MODEL_DET_HEATMAP), td.get(outputs.MODEL_DET_OFFSET),
                td.get(outputs.MODEL_DET_SIZE), td.get(outputs.MODEL_DET_YAW), targets,
            )
            out["loss_det"] = self.det_coef * sum(det.values())
            out.update({f"det_{k}": v.detach() for k, v in det.items()})
        target = self._need(td, t.waypoints).float()
        if self.traj_coef:
            traj, extra = self._traj_terms(td, target)
            out["loss_traj"] = self.traj_coef * traj
            out.update({k: v.detach() for k, v in extra.items()})
        logits = td.get(keys.MODEL_TARGET_SPEED_LOGITS)
        speed_target = self._need(td, t.target_speed)
        if self.speed_coef:
            head = self.model.speed_head
            speed = td.get(keys.OBS_EGO)[..., keys.EGO_FEATURES.index("speed")]
            weight = (speed_change_weights(speed_target, speed, self.brake_weight, self.start_weight)
                      if self.brake_weight or self.start_weight else None)
            out["loss_speed"] = self.speed_coef * speed_loss(
                logits, speed_target, head.bins, speed if head.relative else None, weight
            )
        with torch.no_grad():
            out["ade"] = average_displacement_error(td.get(keys.MODEL_WAYPOINTS), target)
            st = speed_target.float().reshape(logits.shape[:-1])
            out["speed_mae"] = (td.get(outputs.MODEL_TARGET_SPEED).float() - st).abs().mean()
        td_out = TensorDict(out, batch_size=[])
        self._clear_weakrefs(tensordict, td_out, "model_params")
        return td_out


class BaselineLoss(_DrivingLoss):
    """TF++-style loss: L1 waypoints + BEV semantic CE + CenterNet + target-speed CE.

    Args:
        model: a :class:`~dell_rl.modules.BaselineModel` (or any model of
            :mod:`dell_rl.modules`; its waypoints get the L1 loss).

    Keyword Args:
        sem_coef, det_coef, traj_coef, speed_coef: multipliers of the four terms (a zero
            coefficient drops the term from the output).
        aux_only: the first stage of the paper's protocol: ``traj_coef = speed_coef = 0``.
        keep_outputs: also write the model's outputs into the input tensordict.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from dell_rl.data import keys
        >>> from dell_rl.modules import BaselineModel, ModelConfig
        >>> from dell_rl.objectives import BaselineLoss, total_loss
        >>> loss = BaselineLoss(BaselineModel(ModelConfig.from_size("tiny")))
        >>> b = 2
        >>> data = TensorDict({
        ...     keys.OBS_BEV: torch.rand(b, 7, 64, 64), keys.OBS_OBJECTS: torch.zeros(b, 16, 10),
        ...     keys.OBS_EGO: torch.zeros(b, len(keys.EGO_FEATURES)), keys.EXPERT_WAYPOINTS: torch.zeros(b, 10, 2),
        ...     keys.EXPERT_TARGET_SPEED: torch.full((b,), 7.5),
        ...     keys.AUX_BEV_SEMANTIC: torch.zeros(b, 32, 32, dtype=torch.long),
        ...     keys.AUX_BOXES: torch.zeros(b, 16, 7),
        ...     keys.AUX_BOXES_MASK: torch.zeros(b, 16, dtype=torch.bool)}, [b])
        >>> out = loss(data)
        >>> sorted(k for k in out.keys() if k.startswith("loss"))
        ['loss_det', 'loss_sem', 'loss_speed', 'loss_traj']
        >>> total_loss(out).backward()
    """


class DeLLLoss(_DrivingLoss):
    """DeLL loss: ``L_sem + L_det + L_traj + L_speed`` (eq. 6) with the anchor ``L_traj``.

    Args:
        model: a :class:`~dell_rl.modules.DeLLModel`; its trajectory knowledge space needs
            active anchors when the evolutionary decoder is on.

    Keyword Args:
        temperature: ``τ`` of ``Y_probs`` and ``Ŷ_probs`` (default: the model's).
        sem_coef, det_coef, traj_coef, speed_coef, aux_only, keep_outputs: as for
            :class:`BaselineLoss`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from dell_rl.data import keys
        >>> from dell_rl.modules import DeLLModel, ModelConfig
        >>> from dell_rl.objectives import DeLLLoss, total_loss
        >>> model = DeLLModel(ModelConfig.from_size("tiny"))
        >>> model.trajectory_space.set_anchors(torch.randn(6, 10, 2))
        >>> loss = DeLLLoss(model)
        >>> b = 2
        >>> data = TensorDict({
        ...     keys.OBS_BEV: torch.rand(b, 7, 64, 64), keys.OBS_OBJECTS: torch.zeros(b, 16, 10),
        ...     keys.OBS_EGO: torch.zeros(b, len(keys.EGO_FEATURES)), keys.EXPERT_WAYPOINTS: torch.zeros(b, 10, 2),
        ...     keys.EXPERT_TARGET_SPEED: torch.full((b, 1), 7.5),
        ...     keys.AUX_BEV_SEMANTIC: torch.zeros(b, 32, 32, dtype=torch.long),
        ...     keys.AUX_BOXES: torch.zeros(b, 16, 7),
        ...     keys.AUX_BOXES_MASK: torch.zeros(b, 16, dtype=torch.bool)}, [b])
        >>> out = loss(data)
        >>> sorted(k for k in out.keys() if k.startswith(("loss", "traj")))
        ['loss_det', 'loss_sem', 'loss_speed', 'loss_traj', 'traj_best', 'traj_prob', 'traj_weighted']
        >>> total_loss(out).backward()
    """

    def __init__(self, model: DeLLModel, *, temperature: float | None = None, **kwargs) -> None:
        if not isinstance(model, DeLLModel):
            raise TypeError(
                f"DeLLLoss needs a DeLLModel, got {type(model).__name__}; use BaselineLoss for "
                "the baseline"
            )
        super().__init__(model, **kwargs)
        self.temperature = float(model.cfg.temperature if temperature is None else temperature)
        self.smooth_l1_beta = float(model.cfg.smooth_l1_beta)
        self.evolutionary = model.trajectory_decoder is not None
        self.executed_plan_loss = bool(model.cfg.executed_plan_loss)
        self.target_temperature = model.cfg.target_temperature
        #: the model also writes its auxiliary waypoint head's paths (``model.waypoint_aux``)
        self.waypoint_aux = self.evolutionary and model.waypoint_head is not None

    def _traj_terms(self, td: TensorDictBase, target: torch.Tensor) -> tuple[torch.Tensor, dict]:
        if not self.evolutionary:
            return super()._traj_terms(td, target)
        terms = anchor_trajectory_loss(
            td.get(outputs.MODEL_TRAJECTORY_CANDIDATES), td.get(keys.MODEL_ANCHOR_LOGITS),
            td.get(outputs.MODEL_ANCHOR_MASK), target, self.temperature, self.smooth_l1_beta,
            executed=td.get(keys.MODEL_WAYPOINTS) if self.executed_plan_loss else None,
            target_temperature=self.target_temperature,
        )
        total, extra = sum(terms.values()), {f"traj_{k}": v for k, v in terms.items()}
        if self.waypoint_aux:
            aux, aux_terms = self._waypoint_head_terms(
                td, target, outputs.MODEL_AUX_WAYPOINT_MODES, outputs.MODEL_AUX_WAYPOINT_MODE_LOGITS,
                outputs.MODEL_AUX_WAYPOINT_ANCHORS, "traj_aux")
            total = total + aux
            extra.update(aux_terms)
        return total, extra
