"""TorchRL collection: expert rollouts into per-task storages (see :mod:`.collect`)."""

from dell_rl.collectors.collect import (
    PAPER_FRAMES,
    ExpertPolicy,
    collect_all,
    collect_task,
    expert_policy,
    task_frames,
)
from dell_rl.collectors.env_factory import EnvFactory, TrainingRoutes, config_hash

__all__ = [
    "EnvFactory",
    "ExpertPolicy",
    "PAPER_FRAMES",
    "TrainingRoutes",
    "collect_all",
    "collect_task",
    "config_hash",
    "expert_policy",
    "task_frames",
]
