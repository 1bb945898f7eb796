"""dell_rl.trainers: the lifelong trainer, its DPMM refit hook, checkpoints, the ``train:`` config,
and the ranks of a torchrun run (:mod:`dell_rl.trainers.distributed`).

Example:
    >>> from dell_rl.trainers import TrainConfig, protocol_stages
    >>> [s.name for s in protocol_stages(0, TrainConfig())], [s.name for s in protocol_stages(1, TrainConfig())]
    (['aux', 'main'], ['main'])
"""

from dell_rl.trainers.checkpoint import (
    CHECKPOINT_FILE,
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
)
from dell_rl.trainers.config import RefitConfig, TrainConfig
from dell_rl.trainers.distributed import World, current_world
from dell_rl.trainers.frozen_features import FrozenFeatures
from dell_rl.trainers.refit import (
    KnowledgeSpaceRefit,
    fused_features,
    refit_feature_space,
    refit_trajectory_space,
)
from dell_rl.trainers.trainer import (
    LifelongTrainer,
    make_loss,
    make_optimizer,
    protocol_stages,
    rank_batch_size,
    resolve_device,
    trainable_parameters,
)

__all__ = [
    "CHECKPOINT_FILE",
    "CheckpointError",
    "FrozenFeatures",
    "KnowledgeSpaceRefit",
    "LifelongTrainer",
    "RefitConfig",
    "TrainConfig",
    "World",
    "current_world",
    "fused_features",
    "load_checkpoint",
    "make_loss",
    "make_optimizer",
    "protocol_stages",
    "rank_batch_size",
    "refit_feature_space",
    "refit_trajectory_space",
    "resolve_device",
    "save_checkpoint",
    "trainable_parameters",
]
