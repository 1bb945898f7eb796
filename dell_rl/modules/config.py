"""Typed model configuration: :class:`ModelConfig`, its sizes, and the ``model:`` YAML section.

Three sizes ship with the library and as ``configs/<size>.yaml``:

* ``tiny``: the test size (``dim=32``, one layer everywhere), trains in seconds on one CPU core.
* ``default``: a CPU laptop (``dim=128``).
* ``paper``: the paper's widths (§3): ``dim=256``, fused features ``11 × 256`` (2816-d feature
  anchors), 20-d trajectory anchors, a 6-layer query decoder as in TransFuser++.

Example:
    >>> from dell_rl.modules import ModelConfig, load_model_config
    >>> cfg = ModelConfig.from_size("tiny")
    >>> cfg.dim, cfg.fused_dim
    (32, 352)
    >>> load_model_config({"model": {"size": "tiny", "dim": 48}}).dim
    48
    >>> load_model_config({"model": {"dimm": 48}})
    Traceback (most recent call last):
    ...
    ValueError: unknown key(s) in the model config: dimm; valid keys: ...
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from dell_rl.data import keys

__all__ = ["MODEL_SIZES", "ModelConfig", "load_model_config"]

#: number of learnable queries of the scene decoder: one per waypoint plus one for the speed
NUM_QUERIES = keys.NUM_WAYPOINTS + 1
#: dimension of one trajectory (anchor): the flattened ``[10, 2]`` waypoints
TRAJECTORY_DIM = keys.NUM_WAYPOINTS * 2


@dataclass(frozen=True)
class ModelConfig:
    """Every size and switch of the DeLL model and of the TF++-style baseline.

    Args:
        architecture: ``"dell"`` (knowledge spaces, FFEM, TFEM, evolutionary decoder) or
            ``"baseline"`` (TF++-like: backbone, query decoder, waypoint and speed heads).
        dim: token width ``D``; the BEV map is ``[D, 8, 8]`` and ``model/fused`` ``[11, D]``.
        bev_channels: widths of the three BEV CNN stages (strides 2 each after a stride-2 stem,
            so a 64×64 raster gives 32×32, 16×16 and 8×8 maps).
        bev_blocks: residual blocks per stage.
        bev_stem_stride: 2 (a 3×3 stride-2 stem, as in ResNet-style backbones) or 4 (a 4×4
            patchify stem: the first stage then runs at 1/4 of the raster, 16×16 for 64×64,
            and the second keeps its resolution; about 3× cheaper on a CPU).
        fusion_scales: BEV ↔ object cross-attention at both the 1/4 and 1/8 maps (2) or at the
            1/8 map only (1; the 256-token attention at 1/4 is a quarter of a small model's
            forward on a CPU).
        decoder_objects: the scene decoder's memory also holds the object tokens (after the
            fusion), not only the 8×8 BEV tokens and the ego token: a leader's gap then reaches
            the queries at the object list's precision instead of through an 8 m BEV cell.
        speed_head: ``"absolute"`` (bins are target speeds, TransFuser++) or ``"relative"``
            (bins are changes of the ego speed; :class:`~dell_rl.modules.SpeedHead`).
        speed_hold: below 1 m/s the relative speed head stands unless more than half its
            probability speeds up, instead of driving the probability-weighted speed
            (:class:`~dell_rl.modules.SpeedHead` ``hold``); needs ``speed_head: relative``.
        ego_speed_input: the ego's own speed reaches the network as an input (``obs/ego``'s
            ``speed``). False hides it (the relative head still decodes with it): a network
            that sees its speed learns "keep the current speed" from the many cruising frames
            and brakes late (the inertia problem, Codevilla et al. 2019).
        ego_kinematics: the ego token also reads the near-range encoding of the stop-line and
            leader distances and the decelerations that stop at the line / match the leader
            (:func:`~dell_rl.modules.backbone.ego_kinematics`), computed from the ego as the
            network sees it (no speed without ``ego_speed_input``).
        waypoint_modes: paths of the waypoint head (the baseline's, and DeLL's without the
            evolutionary decoder). 1: one regressed path (TF++). ``M > 1``: ``M`` fixed lane
            anchors (stay, one lane left, right, ...) plus regressed offsets and a score each;
            the anchor nearest the expert gets the L1 and the cross-entropy, the best-scored
            path is executed, so a rare choice (leaving a blocked lane) is not averaged into
            staying.
        route_frame: the waypoint head's anchors follow the route (``obs/ego``'s centreline,
            :func:`~dell_rl.modules.heads.route_anchors`) instead of running straight ahead, and
            its offsets are read out from them: the expert's path on a one-lane route is the
            route with the ego's offset decaying, so the head learns only that offset and the
            lane choice, not a junction's 15 m turn (GiveWay seed 1: 9 of 19 failed routes left
            the road at the end of a left turn, the path 4 m short of the expert's). DeLL's
            trajectory knowledge space then clusters the expert's paths minus the route path
            (:func:`~dell_rl.modules.model.route_frame_base`) and its decoder adds it back: its
            anchors, as probes and plots show them, are offsets from the route.
        object_layers: self-attention layers of the object-set encoder.
        fusion_heads: heads of the BEV ↔ object cross-attention (applied at 16×16 and 8×8).
        decoder_layers / decoder_heads: the 11-query transformer decoder.
        ffn_ratio: hidden width of every transformer feed-forward, as a multiple of ``dim``.
        aux_channels: width of the upsampling path of the auxiliary (semantic, CenterNet) heads.
        ffem / tfem / evolutionary_decoder: the ablation switches of the paper; with
            ``evolutionary_decoder=False`` the baseline waypoint head plans.
        feature_anchors_max / trajectory_anchors_max: sizes ``K_max`` of the preallocated
            anchor tables of the feature and trajectory knowledge spaces.
        enhancement_heads: heads of the FFEM / TFEM attentions.
        tfem_identity_init: TFEM starts as the identity (the output projection of its anchor
            attention zero-initialised, as residual branches are in ReZero or ControlNet), so
            before it has learned to read the trajectory anchors it passes the trajectory
            tokens through unchanged, instead of a random function of an anchor table that
            every refit of the trajectory space changes. Off by default: on GiveWay (cpu config,
            run seeds 1-3, eval seed 1, 50 routes) it gave 82 / 94 / 72 % against DeLL's 82 /
            86 / 72 and ``dell-no-tfem``'s 88 / 94 / 82, no gain that three seeds can see.
        waypoint_aux: a DeLL model with the evolutionary decoder keeps the baseline's waypoint
            head (``waypoint_modes`` paths, ``route_frame`` anchors) on the scene decoder's
            trajectory tokens (``model/fused[:10]``, before the FFEM) as an auxiliary task: its
            loss joins ``loss_traj`` and trains the shared decoder, its paths
            (``model/aux_waypoint_modes``) are never driven. The anchor loss alone sends that
            decoder almost nothing: on GiveWay the trajectory knowledge space's anchors already
            lie on the expert's route-frame paths, so the anchor loss starts at 0.005 and its
            gradient into the shared perception stays at 0.000-0.007 over the first 300 steps,
            where the baseline's waypoint L1 sends 1.1-4.0 after its first step, as much as the
            speed loss (``tools/loss_gradients.py``, README). No effect without
            the evolutionary decoder (the waypoint head plans then). Off by default: on GiveWay
            (cpu config, run seeds 1-3, eval seed 1, 50 routes) it gave 72 / 90 / 68 % against
            DeLL's 82 / 86 / 72, so the decoder's missing trajectory gradient is not what DeLL's
            GiveWay gap is made of.
        planner_layers / planner_heads: the planning transformer of the evolutionary decoder.
        executed_plan_loss: ``DeLLLoss`` also regresses the executed plan ``Ŷ_traj`` (paper eq.
            9 as written; issue 21's deviation 3). Off by default: ``L_best`` trains the
            candidate nearest the expert, the text's reading.
        target_temperature: ``"fixed"`` (τ in metres on the candidates' L2 distances, the
            paper's reading) or ``"spread"`` (τ times each frame's spread of those distances;
            :func:`~dell_rl.objectives.trajectory.anchor_trajectory_loss`).
        later_tasks_heads_only: in the stages that freeze the backbone (tasks 2..N of the
            lifelong protocol) DeLL trains only its output heads, the anchor logit and offset
            heads of the evolutionary decoder and the speed head, as the baseline trains its two
            heads; FFEM, TFEM and the planner's anchor embedding, layers and norm stay as task 1
            left them (issue 21's deviation 4: the paper is silent on what trains in later
            tasks; by default DeLL trains all of its planning part there, 278,817 weights of the
            ``cpu`` config against the baseline's 13,845). No effect on a baseline model.
        planner_anchor_attention: its anchor tokens attend to each other (our default; issue
            21's deviation 2). False: paper eq. 5, each anchor token scored on its own, so a
            new anchor leaves the old ones' logits and offsets unchanged.
        temperature: ``τ`` of the anchor softmax (eq. 5 and eq. 8).
        smooth_l1_beta: the SmoothL1 transition (metres) of the anchor trajectory loss (eq. 7,
            9): errors below it get a quadratic, above it a linear penalty.
        top_k: number of most probable candidates blended into the executed plan (top-k routing).
        dropout: dropout of every transformer layer.
        dpmm_gamma0: DP concentration ``γ0`` of both knowledge spaces' DPMMs.
        dpmm_n_laps: memoVB laps per :meth:`refit`.
        dpmm_merge_frozen: the knowledge spaces' DPMMs may merge components that hold a
            finished task's statistics (today's default). False: never (issue 21's deviation 5:
            a merge pulls an old task's anchor toward the new data).
        dpmm_axis_ties: the knowledge spaces' DPMMs turn principal axes tied within this many
            sampling errors toward the coordinate axes (:class:`dell_rl.dpmm.DPMM`'s
            ``axis_ties``, issue 18); 0 takes the eigensolver's axes, as every DeLL table in
            the README up to this switch ran.
        dpmm_feature_projection_dim: PCA dimension the feature space's DPMM clusters in
            (``None``: the full ``11·D`` space, where a diagonal DPMM tends to collapse to one
            cluster; see ``notes/dpmm.md``).
        dpmm_feature_restart_first_task: every FKS refit of the first task starts its DPMM
            afresh, so the PCA map, scaling and prior it keeps for later tasks come from the
            fused features of the network trained so far (at the task's last refit: the trained
            scene decoder), not from the first refit's, when the decoder is still at its random
            initialisation (issue 21's deviation 1). Off by default (today's code).
        size: the preset the values started from (informative; ``from_dict`` applies it first).
    """

    architecture: str = "dell"
    dim: int = 128
    bev_channels: tuple[int, int, int] = (32, 64, 128)
    bev_blocks: tuple[int, int, int] = (1, 1, 2)
    bev_stem_stride: int = 2
    fusion_scales: int = 2
    decoder_objects: bool = False
    speed_head: str = "absolute"
    speed_hold: bool = False
    ego_speed_input: bool = True
    ego_kinematics: bool = False
    waypoint_modes: int = 1
    route_frame: bool = False
    object_layers: int = 1
    fusion_heads: int = 4
    decoder_layers: int = 3
    decoder_heads: int = 4
    ffn_ratio: int = 2
    aux_channels: int = 32
    ffem: bool = True
    tfem: bool = True
    evolutionary_decoder: bool = True
    feature_anchors_max: int = 64
    trajectory_anchors_max: int = 64
    enhancement_heads: int = 4
    tfem_identity_init: bool = False
    waypoint_aux: bool = False
    planner_layers: int = 2
    planner_heads: int = 4
    planner_anchor_attention: bool = True
    later_tasks_heads_only: bool = False
    temperature: float = 1.0
    smooth_l1_beta: float = 1.0
    executed_plan_loss: bool = False
    target_temperature: str = "fixed"
    top_k: int = 1
    dropout: float = 0.0
    dpmm_gamma0: float = 5.0
    dpmm_n_laps: int = 10
    dpmm_merge_frozen: bool = True
    dpmm_axis_ties: float = 1.0
    dpmm_feature_projection_dim: int | None = 32
    dpmm_feature_restart_first_task: bool = False
    size: str = "default"

    def __post_init__(self) -> None:
        if self.architecture not in ("dell", "baseline"):
            raise ValueError(
                f"model.architecture must be 'dell' or 'baseline', got {self.architecture!r}"
            )
        for name in ("dim", "decoder_layers", "planner_layers", "feature_anchors_max",
                     "trajectory_anchors_max", "top_k", "aux_channels", "waypoint_modes"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"model.{name} must be >= 1, got {getattr(self, name)!r}")
        for name in ("decoder_heads", "fusion_heads", "enhancement_heads", "planner_heads"):
            heads = int(getattr(self, name))
            if heads < 1 or self.dim % heads:
                raise ValueError(
                    f"model.{name}={heads} must divide model.dim={self.dim}; pick a divisor"
                )
        if self.bev_stem_stride not in (2, 4):
            raise ValueError(f"model.bev_stem_stride must be 2 or 4, got {self.bev_stem_stride!r}")
        if self.target_temperature not in ("fixed", "spread"):
            raise ValueError(f"model.target_temperature must be 'fixed' or 'spread', got {self.target_temperature!r}")
        if self.speed_head not in ("absolute", "relative"):
            raise ValueError(f"model.speed_head must be 'absolute' or 'relative', got {self.speed_head!r}")
        if self.speed_hold and self.speed_head != "relative":
            raise ValueError("model.speed_hold needs model.speed_head: relative (it decides on speed changes)")
        if self.fusion_scales not in (1, 2):
            raise ValueError(f"model.fusion_scales must be 1 or 2, got {self.fusion_scales!r}")
        if len(self.bev_channels) != 3 or len(self.bev_blocks) != 3:
            raise ValueError(
                "model.bev_channels and model.bev_blocks need three entries (one per stage), "
                f"got {list(self.bev_channels)} and {list(self.bev_blocks)}"
            )
        if self.top_k > self.trajectory_anchors_max:
            raise ValueError(
                f"model.top_k={self.top_k} exceeds model.trajectory_anchors_max="
                f"{self.trajectory_anchors_max}"
            )
        ties = self.dpmm_axis_ties
        if isinstance(ties, bool) or not isinstance(ties, (int, float)) or not (math.isfinite(ties) and ties >= 0):
            raise ValueError(f"model.dpmm_axis_ties must be a finite number >= 0, got {self.dpmm_axis_ties!r}")
        if not self.temperature > 0:
            raise ValueError(f"model.temperature must be > 0, got {self.temperature!r}")
        if not self.smooth_l1_beta >= 0:
            raise ValueError(f"model.smooth_l1_beta must be >= 0 (0: plain L1), got {self.smooth_l1_beta!r}")

    @property
    def fused_dim(self) -> int:
        """Dimension of a flattened ``model/fused`` (``11 · D``), the feature-anchor size."""
        return NUM_QUERIES * self.dim

    @property
    def uses_trajectory_anchors(self) -> bool:
        """Whether any module reads the trajectory knowledge space."""
        return self.architecture == "dell" and (self.tfem or self.evolutionary_decoder)

    @property
    def uses_feature_anchors(self) -> bool:
        """Whether any module reads the feature knowledge space."""
        return self.architecture == "dell" and self.ffem

    @classmethod
    def field_names(cls) -> list[str]:
        """The keys a ``model:`` section may hold."""
        return [f.name for f in dataclasses.fields(cls)]

    @classmethod
    def from_size(cls, size: str, **overrides: Any) -> ModelConfig:
        """The preset ``size`` (``tiny`` | ``default`` | ``paper``), with ``overrides``."""
        if size not in MODEL_SIZES:
            raise ValueError(f"unknown model size {size!r}; choose one of {', '.join(MODEL_SIZES)}")
        return cls.from_dict({**MODEL_SIZES[size], **overrides, "size": size})

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> ModelConfig:
        """Build from a mapping; ``size`` (if given) selects the preset the rest overrides.

        Unknown keys raise a :class:`ValueError` listing the valid ones.
        """
        if not isinstance(values, Mapping):
            raise TypeError(f"the model config must be a mapping, got {type(values).__name__}")
        valid = cls.field_names()
        unknown = sorted(str(k) for k in values if k not in valid)
        if unknown:
            raise ValueError(
                f"unknown key(s) in the model config: {', '.join(unknown)}; "
                f"valid keys: {', '.join(valid)}"
            )
        size = values.get("size", "default")
        if size not in MODEL_SIZES:
            raise ValueError(
                f"unknown model size {size!r}; choose one of {', '.join(MODEL_SIZES)}"
            )
        merged = {**MODEL_SIZES[size], **values, "size": size}
        for name in ("bev_channels", "bev_blocks"):
            merged[name] = tuple(int(v) for v in merged[name])
        return cls(**merged)

    def to_dict(self) -> dict[str, Any]:
        """The ``model:`` section that rebuilds this config (YAML-friendly)."""
        out = {name: getattr(self, name) for name in self.field_names()}
        out["bev_channels"] = list(self.bev_channels)
        out["bev_blocks"] = list(self.bev_blocks)
        return out

    def replace(self, **changes: Any) -> ModelConfig:
        """A copy with ``changes`` (validated like any other config)."""
        return self.from_dict({**self.to_dict(), **changes})


#: the shipped sizes; ``configs/<size>.yaml`` repeat them under ``model:``
MODEL_SIZES: dict[str, dict[str, Any]] = {
    "tiny": dict(
        dim=32,
        bev_channels=(16, 24, 32),
        bev_blocks=(1, 1, 1),
        object_layers=1,
        fusion_heads=2,
        decoder_layers=1,
        decoder_heads=2,
        ffn_ratio=2,
        aux_channels=16,
        feature_anchors_max=16,
        trajectory_anchors_max=32,
        enhancement_heads=2,
        planner_layers=1,
        planner_heads=2,
    ),
    "default": dict(
        dim=128,
        bev_channels=(32, 64, 128),
        bev_blocks=(1, 1, 2),
        object_layers=1,
        fusion_heads=4,
        decoder_layers=3,
        decoder_heads=4,
        ffn_ratio=2,
        aux_channels=32,
        feature_anchors_max=64,
        trajectory_anchors_max=64,
        enhancement_heads=4,
        planner_layers=2,
        planner_heads=4,
    ),
    "paper": dict(
        dim=256,
        bev_channels=(64, 128, 256),
        bev_blocks=(2, 2, 2),
        object_layers=2,
        fusion_heads=8,
        decoder_layers=6,
        decoder_heads=8,
        ffn_ratio=4,
        aux_channels=64,
        feature_anchors_max=64,
        trajectory_anchors_max=64,
        enhancement_heads=8,
        planner_layers=2,
        planner_heads=8,
    ),
}


def load_model_config(source: str | Path | Mapping[str, Any], **overrides: Any) -> ModelConfig:
    """The :class:`ModelConfig` of the ``model:`` section of a YAML file or mapping.

    Args:
        source: a path to a YAML file (``configs/tiny.yaml``), a size name (``"tiny"``), or a
            mapping that holds a ``model:`` section (the other sections are ignored here: they
            belong to the env, data and train configs).
        **overrides: values that replace the file's.
    """
    if isinstance(source, str) and source in MODEL_SIZES:
        return ModelConfig.from_size(source, **overrides)
    if isinstance(source, (str, Path)):
        path = Path(source)
        if not path.is_file():
            raise FileNotFoundError(
                f"model config {str(path)!r} not found; pass a YAML file such as "
                f"configs/default.yaml or a size ({', '.join(MODEL_SIZES)})"
            )
        with path.open() as f:
            source = yaml.safe_load(f) or {}
    if not isinstance(source, Mapping) or "model" not in source:
        raise ValueError(
            "the config has no top-level 'model:' section; add one (see configs/default.yaml)"
        )
    section = source["model"] or {}
    if not isinstance(section, Mapping):
        raise ValueError(f"'model:' must be a mapping, got {type(section).__name__}")
    return ModelConfig.from_dict({**section, **overrides})
