"""The five ability scenarios and their configs."""

from __future__ import annotations

from dell_rl.data.keys import ABILITIES, task_id

_CONFIGS = {
    "EmgBrake": ("dell_rl.envs.scenarios.emg_brake", "EmgBrakeConfig", "EmgBrakeEnv"),
    "TSign": ("dell_rl.envs.scenarios.tsign", "TSignConfig", "TSignEnv"),
    "Merge": ("dell_rl.envs.scenarios.merge", "MergeConfig", "MergeEnv"),
    "Overtake": ("dell_rl.envs.scenarios.overtake", "OvertakeConfig", "OvertakeEnv"),
    "GiveWay": ("dell_rl.envs.scenarios.give_way", "GiveWayConfig", "GiveWayEnv"),
}
assert tuple(_CONFIGS) == ABILITIES


def _entry(ability: str) -> tuple[str, str, str]:
    task_id(ability)  # raises a clear error for an unknown ability
    return _CONFIGS[ability]


def scenario_config_class(ability: str):
    """The config dataclass of ``ability``'s scenario."""
    import importlib

    module, cls, _ = _entry(ability)
    return getattr(importlib.import_module(module), cls)


def entry_point(ability: str) -> str:
    """``module:Class`` of ``ability``'s env, for gymnasium registration."""
    module, _, env = _entry(ability)
    return f"{module}:{env}"
