"""TorchRL collection: expert and DAgger rollouts into per-task storages (:mod:`.collect`, :mod:`.dagger`)."""

from dell_rl.collectors.collect import (
    PAPER_FRAMES,
    ExpertPolicy,
    collect_all,
    collect_task,
    expert_policy,
    task_frames,
)
from dell_rl.collectors.dagger import BetaMixture, collect_dagger
from dell_rl.collectors.env_factory import EnvFactory, TrainingRoutes, config_hash
from dell_rl.collectors.program import program_config

__all__ = [
    "BetaMixture",
    "EnvFactory",
    "ExpertPolicy",
    "PAPER_FRAMES",
    "TrainingRoutes",
    "collect_all",
    "collect_dagger",
    "collect_task",
    "config_hash",
    "expert_policy",
    "program_config",
    "task_frames",
]
