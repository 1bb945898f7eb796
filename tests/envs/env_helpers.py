"""Shared helpers of the env tests: real registered envs, driven by the expert's own action."""

import gymnasium as gym
import numpy as np

import dell_rl  # noqa: F401  (registers the envs)
from dell_rl.data import keys
from dell_rl.envs import env_id


def make(ability: str, config: dict | None = None) -> gym.Env:
    return gym.make(env_id(ability), config=config)


def flat_obs(obs: dict) -> dict:
    """``{("obs", "bev"): array, ...}`` of a nested observation."""
    return {(g, k): v for g, sub in obs.items() for k, v in sub.items()}


def expert_action(obs: dict) -> np.ndarray:
    return obs["expert"]["action"]


def rollout(env: gym.Env, seed: int, steps: int, policy=expert_action):
    """Observations and infos of up to ``steps`` steps (stops at the episode end)."""
    obs, info = env.reset(seed=seed)
    frames, infos = [flat_obs(obs)], [info]
    for _ in range(steps):
        obs, _, terminated, truncated, info = env.step(policy(obs))
        frames.append(flat_obs(obs))
        infos.append(info)
        if terminated or truncated:
            break
    return frames, infos


def run_to_end(env: gym.Env, seed: int, policy=expert_action, max_steps: int = 2000):
    """The info of the last step of a whole episode."""
    obs, info = env.reset(seed=seed)
    for _ in range(max_steps):
        obs, _, terminated, truncated, info = env.step(policy(obs))
        if terminated or truncated:
            return info
    raise AssertionError(f"episode did not end within {max_steps} steps")


def assert_frames_equal(a: dict, b: dict, only=None) -> None:
    assert a.keys() == b.keys()
    for key in a if only is None else only:
        np.testing.assert_array_equal(a[key], b[key], err_msg=str(key))


LABEL_KEYS = [
    keys.EXPERT_WAYPOINTS, keys.EXPERT_TARGET_SPEED, keys.EXPERT_ACTION,
    keys.AUX_BEV_SEMANTIC, keys.AUX_BOXES, keys.AUX_BOXES_MASK,
]


