"""Gymnasium scenario suite: five abilities on highway-env, fast observations, scoring."""

from dell_rl.envs.base import DrivingEnv, observation_space
from dell_rl.envs.config import Confounders, EnvConfig
from dell_rl.envs.registration import env_id, register_all
from dell_rl.envs.scoring import PENALTIES, driving_score

__all__ = [
    "Confounders",
    "DrivingEnv",
    "EnvConfig",
    "PENALTIES",
    "driving_score",
    "env_id",
    "observation_space",
    "register_all",
]
