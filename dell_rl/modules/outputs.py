"""Model output keys beyond :mod:`dell_rl.data.keys` (inspection and auxiliary outputs).

The plan keys (``model/fused``, ``model/waypoints``, ``model/target_speed_logits``,
``model/anchor_logits``, ``model/anchor_offsets``) live in :mod:`dell_rl.data.keys`; the keys
below are written by the modules of this package and read by :mod:`dell_rl.objectives`.
Shapes are per frame (a batch adds ``[B]``); ``K_f`` / ``K_t`` are the *table* sizes
``feature_anchors_max`` / ``trajectory_anchors_max`` of :class:`~dell_rl.modules.ModelConfig`
(inactive rows are masked: logits ``-inf``, attention and probabilities ``0``).

Example:
    >>> from dell_rl.modules import outputs
    >>> outputs.MODEL_FFEM_GATE
    ('model', 'ffem_gate')
"""

from __future__ import annotations

from dell_rl.data import keys

__all__ = [
    "MODEL_ANCHOR_MASK",
    "MODEL_ANCHOR_PROBS",
    "MODEL_AUX_WAYPOINT_ANCHORS",
    "MODEL_AUX_WAYPOINT_MODE_LOGITS",
    "MODEL_AUX_WAYPOINT_MODES",
    "MODEL_BEV_SEMANTIC_LOGITS",
    "MODEL_DET_HEATMAP",
    "MODEL_DET_OFFSET",
    "MODEL_DET_SIZE",
    "MODEL_DET_YAW",
    "MODEL_FFEM_ATTENTION",
    "MODEL_FFEM_GATE",
    "MODEL_PLANNER_ATTENTION",
    "MODEL_TARGET_SPEED",
    "MODEL_TFEM_ATTENTION",
    "MODEL_TFEM_GATE",
    "MODEL_TRAJECTORY_CANDIDATES",
    "MODEL_WAYPOINT_ANCHORS",
    "MODEL_WAYPOINT_MODE_LOGITS",
    "MODEL_WAYPOINT_MODES",
]

#: float ``[C_sem, h, w]``: BEV semantic logits over ``keys.BEV_SEMANTIC_CLASSES`` at the
#: ``aux/bev_semantic`` resolution
MODEL_BEV_SEMANTIC_LOGITS = ("model", "bev_semantic_logits")
#: float ``[1, h, w]``: CenterNet centre-heatmap logits (one class: agents)
MODEL_DET_HEATMAP = ("model", "det_heatmap")
#: float ``[2, h, w]``: sub-cell centre offset (rows, cols), in cells, in [0, 1)
MODEL_DET_OFFSET = ("model", "det_offset")
#: float ``[2, h, w]``: box (length, width) in metres
MODEL_DET_SIZE = ("model", "det_size")
#: float ``[2, h, w]``: box heading as (sin yaw, cos yaw), ego frame
MODEL_DET_YAW = ("model", "det_yaw")

#: float ``[11, D]``: FFEM gate ``w`` of eq. 4
MODEL_FFEM_GATE = ("model", "ffem_gate")
#: float ``[11, K_f]``: FFEM cross-attention of each fused token over the feature anchors
#: (head-averaged; ``1 - sum`` went to the learned "no anchor" token)
MODEL_FFEM_ATTENTION = ("model", "ffem_attention")
#: float ``[10, D]``: TFEM gate
MODEL_TFEM_GATE = ("model", "tfem_gate")
#: float ``[10, K_t]``: TFEM cross-attention of trajectory token ``t`` over the anchors' step ``t``
MODEL_TFEM_ATTENTION = ("model", "tfem_attention")
#: float ``[K_t, 10]``: last planning layer's attention of each anchor token over ``traj'``
MODEL_PLANNER_ATTENTION = ("model", "planner_attention")
#: float ``[K_t, 20]``: candidate trajectories ``anchors + offsets`` (eq. 5), ``0`` if inactive
MODEL_TRAJECTORY_CANDIDATES = ("model", "trajectory_candidates")
#: float ``[K_t]``: temperature softmax of the anchor logits
MODEL_ANCHOR_PROBS = ("model", "anchor_probs")
#: bool ``[K_t]``: which rows of the trajectory anchor table are active
MODEL_ANCHOR_MASK = ("model", "anchor_mask")
#: float ``[]``: probability-weighted target speed in m/s over ``keys.TARGET_SPEED_CLASSES``
MODEL_TARGET_SPEED = keys.MODEL_TARGET_SPEED
#: float ``[M, 10, 2]``: the ``model.waypoint_modes`` paths of a multi-path waypoint head
#: (``model/waypoints`` is the one with the highest logit)
MODEL_WAYPOINT_MODES = ("model", "waypoint_modes")
#: float ``[M]``: their scores
MODEL_WAYPOINT_MODE_LOGITS = ("model", "waypoint_mode_logits")
#: float ``[M, 10, 2]``: the anchors those paths are offsets from, with ``model.route_frame``
#: (:func:`~dell_rl.modules.heads.route_anchors`; fixed anchors are the head's buffer)
MODEL_WAYPOINT_ANCHORS = ("model", "waypoint_anchors")
#: float ``[M, 10, 2]``: the paths of DeLL's auxiliary waypoint head (``model.waypoint_aux``:
#: the baseline's head on the scene decoder's trajectory tokens, trained, never driven)
MODEL_AUX_WAYPOINT_MODES = ("model", "aux_waypoint_modes")
#: float ``[M]``: their scores (``model.waypoint_modes > 1``)
MODEL_AUX_WAYPOINT_MODE_LOGITS = ("model", "aux_waypoint_mode_logits")
#: float ``[M, 10, 2]``: their route-frame anchors (``model.route_frame``, ``M > 1``)
MODEL_AUX_WAYPOINT_ANCHORS = ("model", "aux_waypoint_anchors")
