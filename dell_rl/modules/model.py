"""The two driving models as TensorDictModules: the TF++-style baseline and DeLL.

:class:`BaselineModel` (TF++-like)::

    obs ─► PerceptionBackbone ─► BEV map [D, 8, 8] ─► AuxiliaryHeads (semantic, CenterNet)
                              └► SceneDecoder (11 queries + ego token) ─► model/fused [11, D]
    fused[:10] ─► WaypointHead ─► model/waypoints      fused[10] ─► SpeedHead ─► speed logits

:class:`DeLLModel` (paper §3) adds the two knowledge spaces and::

    fused ─► FFEM(A_feat) ─► fused' ─┬ [:10] ─► TFEM(A_traj) ─► traj' ─► EvolutionaryTrajectoryDecoder
                                     └ [10]  ─► SpeedHead

with the ablation switches ``ffem``, ``tfem`` and ``evolutionary_decoder`` of
:class:`~dell_rl.modules.ModelConfig` (a switched-off module is skipped; without the
evolutionary decoder the baseline :class:`~dell_rl.modules.WaypointHead` plans).

Both read ``obs/bev``, ``obs/objects``, ``obs/ego`` with any leading batch shape and write
``model/fused``, ``model/waypoints``, ``model/target_speed_logits``, ``model/target_speed``
and (while :attr:`~BaselineModel.compute_aux` is true, the default) the auxiliary outputs of
:mod:`dell_rl.modules.outputs`. DeLL also writes the anchor outputs (``model/anchor_logits``,
``model/anchor_offsets``, ``model/anchor_probs``, ``model/anchor_mask``,
``model/trajectory_candidates``) and the inspection outputs (``model/ffem_gate``,
``model/ffem_attention``, ``model/tfem_gate``, ``model/tfem_attention``,
``model/planner_attention``) of the modules that are switched on.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from dell_rl.data import keys
    >>> from dell_rl.modules import DeLLModel, ModelConfig
    >>> model = DeLLModel(ModelConfig.from_size("tiny"))
    >>> model.trajectory_space.set_anchors(torch.randn(5, 10, 2))
    >>> td = TensorDict({keys.OBS_BEV: torch.rand(3, 7, 64, 64),
    ...                  keys.OBS_OBJECTS: torch.zeros(3, 16, 10),
    ...                  keys.OBS_EGO: torch.zeros(3, len(keys.EGO_FEATURES))}, batch_size=[3])
    >>> out = model(td)
    >>> out[keys.MODEL_WAYPOINTS].shape, out[keys.MODEL_ANCHOR_LOGITS].shape
    (torch.Size([3, 10, 2]), torch.Size([3, 32]))
    >>> out[keys.MODEL_FUSED].shape
    torch.Size([3, 11, 32])
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Iterator

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from dell_rl.data import keys
from dell_rl.modules import outputs
from dell_rl.modules.aux_heads import AuxiliaryHeads
from dell_rl.modules.backbone import PerceptionBackbone
from dell_rl.modules.config import ModelConfig
from dell_rl.modules.enhancement import FFEM, TFEM
from dell_rl.modules.heads import SpeedHead, WaypointHead, route_anchors, route_points, select_path
from dell_rl.modules.knowledge_space import FeatureKnowledgeSpace, TrajectoryKnowledgeSpace
from dell_rl.modules.scene_decoder import SceneDecoder
from dell_rl.modules.trajectory_decoder import EvolutionaryTrajectoryDecoder

__all__ = ["AUX_OUT_KEYS", "BaselineModel", "DeLLModel", "make_model"]

#: auxiliary outputs, keyed by the names :class:`AuxiliaryHeads` returns
AUX_OUT_KEYS = {
    "bev_semantic_logits": outputs.MODEL_BEV_SEMANTIC_LOGITS,
    "det_heatmap": outputs.MODEL_DET_HEATMAP,
    "det_offset": outputs.MODEL_DET_OFFSET,
    "det_size": outputs.MODEL_DET_SIZE,
    "det_yaw": outputs.MODEL_DET_YAW,
}
_IN_KEYS = [keys.OBS_BEV, keys.OBS_OBJECTS, keys.OBS_EGO]
_SPEED = keys.EGO_FEATURES.index("speed")


def route_frame_base(ego: torch.Tensor) -> torch.Tensor:
    """The path ``[N, 10, 2]`` that route-frame trajectory anchors are relative to: the route
    with the ego's offset from it decaying (the one-mode :func:`route_anchors`), of ``obs/ego [N, E]``.
    With ``model.route_frame`` DeLL's trajectory knowledge space clusters the expert's waypoints
    minus this path, and its decoder adds it back to every candidate."""
    return route_anchors(route_points(ego), 1)[:, 0]


class BaselineModel(TensorDictModuleBase):
    """TF++-style model: backbone, 11-query decoder, waypoint and speed heads, aux heads.

    Args:
        cfg: model config (its ``architecture`` is ignored here; see :func:`make_model`).
        spec: observation sizes (default :class:`dell_rl.data.keys.ObservationSpec`).
    """

    in_keys = list(_IN_KEYS)

    def __init__(self, cfg: ModelConfig, spec: keys.ObservationSpec | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        self.spec = spec or keys.ObservationSpec()
        self.backbone = PerceptionBackbone(cfg, self.spec)
        self.aux_heads = AuxiliaryHeads(cfg, self.spec)
        self.scene_decoder = SceneDecoder(cfg)
        self.waypoint_head = WaypointHead(cfg.dim, cfg.waypoint_modes)
        self.speed_head = SpeedHead(cfg.dim, relative=cfg.speed_head == "relative", hold=cfg.speed_hold)
        #: compute the auxiliary heads (turn off for driving: the plan does not need them)
        self.compute_aux = True
        self._fused_given = False
        self.out_keys = self._out_keys()

    def _out_keys(self) -> list:
        out = [
            keys.MODEL_FUSED, keys.MODEL_WAYPOINTS, keys.MODEL_TARGET_SPEED_LOGITS,
            outputs.MODEL_TARGET_SPEED, *AUX_OUT_KEYS.values(),
        ]
        if self._plans_with_waypoint_head() and self.cfg.waypoint_modes > 1:
            out += [outputs.MODEL_WAYPOINT_MODES, outputs.MODEL_WAYPOINT_MODE_LOGITS]
            if self.cfg.route_frame:
                out.append(outputs.MODEL_WAYPOINT_ANCHORS)
        return out

    def _plans_with_waypoint_head(self) -> bool:
        return True

    def _waypoints(self, tokens: torch.Tensor, ego: torch.Tensor) -> dict:
        """The waypoint head's writes for trajectory tokens ``[N, 10, D]`` and ``obs/ego [N, E]``."""
        anchors = route_anchors(route_points(ego), self.cfg.waypoint_modes) if self.cfg.route_frame else None
        paths, logits = self.waypoint_head.paths(tokens, anchors)
        if logits is None:
            return {keys.MODEL_WAYPOINTS: paths[:, 0]}
        writes = {keys.MODEL_WAYPOINTS: select_path(paths, logits),
                  outputs.MODEL_WAYPOINT_MODES: paths, outputs.MODEL_WAYPOINT_MODE_LOGITS: logits}
        if anchors is not None:
            writes[outputs.MODEL_WAYPOINT_ANCHORS] = anchors
        return writes

    # --- parameter groups (the lifelong protocol freezes the backbone after task 1) ------------
    def backbone_modules(self) -> list[nn.Module]:
        """The perception part: backbone, auxiliary heads and the 11-query scene decoder."""
        return [self.backbone, self.aux_heads, self.scene_decoder]

    def backbone_parameters(self) -> Iterator[nn.Parameter]:
        for m in self.backbone_modules():
            yield from m.parameters()

    def frozen_in_later_tasks(self) -> list[nn.Module]:
        """What a stage that freezes the backbone keeps fixed: :meth:`backbone_modules`."""
        return self.backbone_modules()

    def head_parameters(self) -> Iterator[nn.Parameter]:
        """Every parameter outside :meth:`backbone_modules` (the planning part)."""
        ids = {id(p) for p in self.backbone_parameters()}
        return (p for p in self.parameters() if id(p) not in ids)

    def driving_copy(self) -> BaselineModel:
        """A copy for driving on the CPU (evaluation, DAgger rollouts) in eval mode, with no
        parameter requiring gradients; this model is left as it is.

        The flags matter even under ``no_grad``: with the backbone a later task froze
        (``requires_grad`` off there, on elsewhere) the copy drove a route differently, in the
        7th digit of its route completion, from a copy of the same weights loaded from the
        checkpoint (all on), so a resumed run's evaluation differed from the uninterrupted
        one's (``tests/study/test_protocol.py``, kill during the evaluation after task 2)."""
        clone = copy.deepcopy(self, self._driving_memo()).cpu().eval()
        clone.requires_grad_(False)
        return clone

    @contextlib.contextmanager
    def planning(self) -> Iterator[BaselineModel]:
        """Eval mode without the auxiliary heads for the ``with`` block; every submodule's
        previous mode and :attr:`compute_aux` restored after it (driving, refits, probes).

        Each submodule gets its own mode back, not ``train()`` on the whole model: a later
        task's frozen backbone is in eval mode inside a training model, and ``train()`` would
        wake its batch norms, which then re-estimated their statistics on the new task's
        frames for the epoch after every feature-space refit."""
        was_training, had_aux = self.training, self.compute_aux
        modes = [(m, m.training) for m in self.modules()] if was_training else []
        if was_training:  # Module.train walks every submodule: 11 % of a lockstep evaluation
            self.eval()
        self.compute_aux = False
        try:
            yield self
        finally:
            for m, mode in modes:
                m.training = mode
            self.compute_aux = had_aux

    @contextlib.contextmanager
    def reading_fused(self, enabled: bool = True) -> Iterator[BaselineModel]:
        """For the ``with`` block, a tensordict that carries ``model/fused`` is planned from it
        and the perception does not run (a frozen perception's features computed once,
        :class:`~dell_rl.trainers.FrozenFeatures`); one without it is perceived as always.
        The auxiliary heads read the perception's maps, so :attr:`compute_aux` must be off.

        Example:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from dell_rl.data import keys
            >>> from dell_rl.modules import BaselineModel, ModelConfig
            >>> model = BaselineModel(ModelConfig.from_size("tiny")).eval()
            >>> model.compute_aux = False
            >>> td = TensorDict({keys.OBS_BEV: torch.rand(2, 7, 64, 64),
            ...                  keys.OBS_OBJECTS: torch.zeros(2, 16, 10),
            ...                  keys.OBS_EGO: torch.zeros(2, len(keys.EGO_FEATURES))}, batch_size=[2])
            >>> fused = model(td.clone())[keys.MODEL_FUSED]
            >>> with model.reading_fused():
            ...     out = model(td.clone().set(keys.MODEL_FUSED, fused))
            >>> torch.equal(out[keys.MODEL_WAYPOINTS], model(td.clone())[keys.MODEL_WAYPOINTS])
            True
        """
        if enabled and self.compute_aux:
            raise RuntimeError("reading_fused needs compute_aux off: the auxiliary heads read the "
                               "perception's maps, which a given model/fused skips")
        was = self._fused_given
        self._fused_given = bool(enabled)
        try:
            yield self
        finally:
            self._fused_given = was

    def _driving_memo(self) -> dict:
        """``deepcopy`` memo of the state the copy leaves behind (None for everything here)."""
        return {}

    # --- forward ------------------------------------------------------------------------------
    def _inputs(self, td: TensorDictBase) -> tuple[torch.Size, torch.Tensor, ...]:
        shapes = self.spec.shapes()
        got = []
        for key in _IN_KEYS:
            if key not in td.keys(include_nested=True):
                raise KeyError(f"{type(self).__name__} needs {key} in the input tensordict")
            x = td.get(key)
            want = shapes[key]
            if tuple(x.shape[x.ndim - len(want):]) != want:
                raise ValueError(
                    f"{key} has per-frame shape {tuple(x.shape[x.ndim - len(want):])}, the "
                    f"model was built for {want} (keys.ObservationSpec)"
                )
            got.append(x)
        bev, objects, ego = got
        lead = bev.shape[:-3]
        return (
            lead,
            bev.reshape(-1, *bev.shape[-3:]),  # uint8 or float: the backbone scales it
            objects.reshape(-1, *objects.shape[-2:]).float(),
            self._ego_input(ego.reshape(-1, ego.shape[-1]).float()),
        )

    def _ego_input(self, ego: torch.Tensor) -> torch.Tensor:
        """``obs/ego`` as the network sees it (the speed zeroed without ``cfg.ego_speed_input``)."""
        if self.cfg.ego_speed_input:
            return ego
        return ego.index_fill(-1, torch.tensor([_SPEED], device=ego.device), 0.0)

    def perceive(self, td: TensorDictBase) -> tuple[torch.Size, torch.Tensor, dict]:
        """Backbone, aux heads and scene decoder; returns ``(lead, fused [N, 11, D], writes)``."""
        lead, bev, objects, ego = self._inputs(td)
        feats = self.backbone(bev, objects)
        writes = {}
        if self.compute_aux:
            for name, val in self.aux_heads(feats.bev_map, feats.stage_maps).items():
                writes[AUX_OUT_KEYS[name]] = val
        fused = self.scene_decoder(feats.bev_map, ego, feats.object_tokens, feats.object_padding)
        writes[keys.MODEL_FUSED] = fused
        return lead, fused, writes

    def plan(self, fused: torch.Tensor, ego: torch.Tensor) -> dict:
        """Plan from the fused tokens ``[N, 11, D]`` and ``obs/ego [N, E]`` (the speed head
        decodes with the ego speed, a route-frame waypoint head reads the route): waypoint head
        on ``[:10]``, speed head on ``[10]``."""
        logits = self.speed_head(fused[:, keys.NUM_WAYPOINTS])
        return {
            **self._waypoints(fused[:, : keys.NUM_WAYPOINTS], ego),
            keys.MODEL_TARGET_SPEED_LOGITS: logits,
            outputs.MODEL_TARGET_SPEED: self.speed_head.decode(logits, ego[:, _SPEED]),
        }

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        ego = tensordict.get(keys.OBS_EGO)
        if self._fused_given and keys.MODEL_FUSED in tensordict.keys(include_nested=True):
            lead = ego.shape[:-1]
            fused = tensordict.get(keys.MODEL_FUSED)
            fused = fused.reshape(-1, *fused.shape[-2:])
            writes = {keys.MODEL_FUSED: fused}
        else:
            lead, fused, writes = self.perceive(tensordict)
        writes.update(self.plan(fused, ego.reshape(-1, ego.shape[-1])))
        for key, val in writes.items():
            tensordict.set(key, val.reshape(tuple(lead) + tuple(val.shape[1:])))
        return tensordict


class DeLLModel(BaselineModel):
    """DeLL: the baseline's perception plus knowledge spaces, FFEM, TFEM and the evolutionary
    trajectory decoder (each switchable by ``cfg.ffem``, ``cfg.tfem``,
    ``cfg.evolutionary_decoder``).

    Attributes:
        feature_space: :class:`FeatureKnowledgeSpace` (``11·D``-d anchors for the FFEM).
        trajectory_space: :class:`TrajectoryKnowledgeSpace` (20-d anchors for TFEM and decoder).

    Both spaces exist whatever the switches (so checkpoints of ablations share one layout).
    The evolutionary decoder needs at least one active trajectory anchor; the FFEM and TFEM
    work with none (their enhancement is then the identity plus the gate's mix). With
    ``cfg.waypoint_aux`` the baseline's waypoint head stays, on the scene decoder's trajectory
    tokens, and writes ``model/aux_waypoint_modes`` (and its logits and anchors) for the loss.
    """

    def __init__(self, cfg: ModelConfig, spec: keys.ObservationSpec | None = None) -> None:
        self._switches = (cfg.ffem, cfg.tfem, cfg.evolutionary_decoder)
        super().__init__(cfg, spec)
        d = cfg.dim
        self.feature_space = FeatureKnowledgeSpace(
            cfg.fused_dim, cfg.feature_anchors_max, gamma0=cfg.dpmm_gamma0,
            n_laps=cfg.dpmm_n_laps,
            dpmm_kwargs={"projection_dim": cfg.dpmm_feature_projection_dim,
                         "merge_frozen": cfg.dpmm_merge_frozen, "axis_ties": cfg.dpmm_axis_ties},
            restart_first_task=cfg.dpmm_feature_restart_first_task,
        )
        self.trajectory_space = TrajectoryKnowledgeSpace(
            cfg.trajectory_anchors_max, gamma0=cfg.dpmm_gamma0, n_laps=cfg.dpmm_n_laps,
            dpmm_kwargs={"merge_frozen": cfg.dpmm_merge_frozen, "axis_ties": cfg.dpmm_axis_ties},
        )
        self.ffem = FFEM(d, cfg.enhancement_heads) if cfg.ffem else None
        self.tfem = TFEM(d, cfg.enhancement_heads, identity_init=cfg.tfem_identity_init) if cfg.tfem else None
        if cfg.evolutionary_decoder:
            self.trajectory_decoder = EvolutionaryTrajectoryDecoder(
                d, cfg.planner_heads, cfg.planner_layers, temperature=cfg.temperature,
                top_k=cfg.top_k, ffn_ratio=cfg.ffn_ratio, dropout=cfg.dropout,
                anchor_attention=cfg.planner_anchor_attention,
            )
            if not cfg.waypoint_aux:  # kept as an auxiliary with waypoint_aux (built above either way)
                del self.waypoint_head
                self.waypoint_head = None
        else:
            self.trajectory_decoder = None

    def _driving_memo(self) -> dict:
        """The knowledge spaces' DPMM fitting state stays behind (``None`` in the copy): driving
        reads only the anchor tables, and the memo's tensors cannot be handed to spawned
        collector workers ("bad value(s) in fds_to_keep" on Python 3.11)."""
        return {id(space.dpmm): None for space in (self.feature_space, self.trajectory_space)
                if space.dpmm is not None}

    def frozen_in_later_tasks(self) -> list[nn.Module]:
        """:meth:`backbone_modules`, and with ``cfg.later_tasks_heads_only`` also the FFEM, the
        TFEM and the evolutionary decoder but for its logit and offset heads."""
        frozen = super().frozen_in_later_tasks()
        if self.cfg.later_tasks_heads_only:
            frozen += [m for m in (self.ffem, self.tfem) if m is not None]
            if self.trajectory_decoder is not None:
                dec = self.trajectory_decoder
                frozen += [dec.embed, dec.layers, dec.norm]
        return frozen

    def _plans_with_waypoint_head(self) -> bool:
        return not self._switches[2]

    def _out_keys(self) -> list:
        ffem, tfem, evo = self._switches
        out = super()._out_keys()
        if ffem:
            out += [outputs.MODEL_FFEM_GATE, outputs.MODEL_FFEM_ATTENTION]
        if tfem:
            out += [outputs.MODEL_TFEM_GATE, outputs.MODEL_TFEM_ATTENTION]
        if evo and self.cfg.waypoint_aux:
            out.append(outputs.MODEL_AUX_WAYPOINT_MODES)
            if self.cfg.waypoint_modes > 1:
                out.append(outputs.MODEL_AUX_WAYPOINT_MODE_LOGITS)
                if self.cfg.route_frame:
                    out.append(outputs.MODEL_AUX_WAYPOINT_ANCHORS)
        if evo:
            out += [
                keys.MODEL_ANCHOR_LOGITS, keys.MODEL_ANCHOR_OFFSETS, outputs.MODEL_ANCHOR_PROBS,
                outputs.MODEL_ANCHOR_MASK, outputs.MODEL_TRAJECTORY_CANDIDATES,
                outputs.MODEL_PLANNER_ATTENTION,
            ]
        return out

    def _aux_waypoints(self, tokens: torch.Tensor, ego: torch.Tensor) -> dict:
        """The auxiliary waypoint head's writes (``cfg.waypoint_aux``), under the aux keys."""
        head = self._waypoints(tokens, ego)
        modes = head.get(outputs.MODEL_WAYPOINT_MODES, head[keys.MODEL_WAYPOINTS].unsqueeze(1))
        writes = {outputs.MODEL_AUX_WAYPOINT_MODES: modes}
        if outputs.MODEL_WAYPOINT_MODE_LOGITS in head:
            writes[outputs.MODEL_AUX_WAYPOINT_MODE_LOGITS] = head[outputs.MODEL_WAYPOINT_MODE_LOGITS]
        if outputs.MODEL_WAYPOINT_ANCHORS in head:
            writes[outputs.MODEL_AUX_WAYPOINT_ANCHORS] = head[outputs.MODEL_WAYPOINT_ANCHORS]
        return writes

    def plan(self, fused: torch.Tensor, ego: torch.Tensor) -> dict:
        writes = {}
        n = fused.shape[0]
        if self.trajectory_decoder is not None and self.waypoint_head is not None:
            writes.update(self._aux_waypoints(fused[:, : keys.NUM_WAYPOINTS], ego))
        if self.ffem is not None:
            anchors, mask = self.feature_space.table()
            fused, gate, attn = self.ffem(fused, anchors, mask)
            writes[outputs.MODEL_FFEM_GATE] = gate
            writes[outputs.MODEL_FFEM_ATTENTION] = attn
        traj = fused[:, : keys.NUM_WAYPOINTS]
        t_anchors, t_mask = self.trajectory_space.table()
        if self.tfem is not None:
            traj, gate, attn = self.tfem(traj, t_anchors, t_mask)
            writes[outputs.MODEL_TFEM_GATE] = gate
            writes[outputs.MODEL_TFEM_ATTENTION] = attn
        logits = self.speed_head(fused[:, keys.NUM_WAYPOINTS])
        writes[keys.MODEL_TARGET_SPEED_LOGITS] = logits
        writes[outputs.MODEL_TARGET_SPEED] = self.speed_head.decode(logits, ego[:, _SPEED])
        if self.trajectory_decoder is None:
            writes.update(self._waypoints(traj, ego))
            return writes
        dec = self.trajectory_decoder(traj, t_anchors, t_mask)
        if self.cfg.route_frame:  # the anchors are paths relative to the route: add it back
            base = route_frame_base(ego)
            dec["waypoints"] = dec["waypoints"] + base
            dec["candidates"] = dec["candidates"] + base.reshape(n, 1, -1)
        writes[keys.MODEL_WAYPOINTS] = dec["waypoints"]
        writes[keys.MODEL_ANCHOR_LOGITS] = dec["logits"]
        writes[keys.MODEL_ANCHOR_OFFSETS] = dec["offsets"]
        writes[outputs.MODEL_ANCHOR_PROBS] = dec["probs"]
        writes[outputs.MODEL_TRAJECTORY_CANDIDATES] = dec["candidates"]
        writes[outputs.MODEL_PLANNER_ATTENTION] = dec["attention"]
        writes[outputs.MODEL_ANCHOR_MASK] = t_mask.unsqueeze(0).expand(n, -1)
        return writes


def make_model(
    cfg: ModelConfig, spec: keys.ObservationSpec | None = None
) -> BaselineModel:
    """:class:`DeLLModel` or :class:`BaselineModel`, by ``cfg.architecture``."""
    if cfg.architecture == "baseline":
        return BaselineModel(cfg, spec)
    return DeLLModel(cfg, spec)
