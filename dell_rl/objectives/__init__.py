"""dell_rl.objectives: the losses of the driving models (torchrl ``LossModule`` style).

:class:`DeLLLoss` (paper eq. 6–9) and :class:`BaselineLoss` (TF++: L1 waypoints), sharing the
auxiliary (semantic, CenterNet) and speed terms of :mod:`dell_rl.objectives.aux`.
"""

from dell_rl.objectives.aux import (
    SIZE_SCALE_M,
    centernet_targets,
    detection_loss,
    focal_heatmap_loss,
    semantic_loss,
    speed_loss,
)
from dell_rl.objectives.driving import BaselineLoss, DeLLLoss, total_loss
from dell_rl.objectives.gradients import term_gradient_norms
from dell_rl.objectives.trajectory import (
    anchor_trajectory_loss,
    average_displacement_error,
    multi_path_loss,
)

__all__ = [
    "SIZE_SCALE_M",
    "BaselineLoss",
    "DeLLLoss",
    "anchor_trajectory_loss",
    "average_displacement_error",
    "centernet_targets",
    "detection_loss",
    "focal_heatmap_loss",
    "semantic_loss",
    "speed_loss",
    "multi_path_loss",
    "term_gradient_norms",
    "total_loss",
]
