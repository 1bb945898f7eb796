"""Gymnasium ids of the five abilities, registered when :mod:`dell_rl` is imported.

Example:
    >>> import gymnasium as gym
    >>> import dell_rl
    >>> from dell_rl.envs import env_id
    >>> env_id("Merge"), env_id("Merge") in gym.registry
    ('dell/Merge-v0', True)
"""

from __future__ import annotations

import gymnasium as gym

from dell_rl.data.keys import ABILITIES, task_id
from dell_rl.envs.scenarios import entry_point


def env_id(ability: str) -> str:
    """The gymnasium id of ``ability`` (raises ``ValueError`` for an unknown ability)."""
    task_id(ability)
    return f"dell/{ability}-v0"


def register_all() -> None:
    for ability in ABILITIES:
        if env_id(ability) not in gym.registry:
            gym.register(id=env_id(ability), entry_point=entry_point(ability), disable_env_checker=True)
