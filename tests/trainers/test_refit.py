"""Knowledge-space refits on real expert frames."""

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict

from dell_rl.data import keys
from dell_rl.envs import env_id
from dell_rl.modules import DeLLModel, ModelConfig
from dell_rl.trainers.refit import refit_trajectory_space

TINY = ModelConfig.from_size("tiny")


def expert_frames(ability: str, seeds, steps: int = 300) -> TensorDict:
    """``obs/ego`` and ``expert/waypoints`` of the expert driving ``ability`` from each seed."""
    env = gym.make(env_id(ability))
    ego, waypoints = [], []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        for _ in range(steps):
            ego.append(obs["obs"]["ego"])
            waypoints.append(obs["expert"]["waypoints"])
            obs, _, terminated, truncated, _ = env.step(obs["expert"]["action"])
            if terminated or truncated:
                break
    return TensorDict({keys.OBS_EGO: torch.as_tensor(np.stack(ego)),
                       keys.EXPERT_WAYPOINTS: torch.as_tensor(np.stack(waypoints))}, batch_size=[len(ego)])


def test_a_route_frame_trajectory_space_clusters_the_paths_relative_to_the_route():
    """GiveWay's turns spread the expert's ego-frame paths over 15 m; relative to the route
    (``model.route_frame``) they are the route itself, and the trajectory anchors sit within
    centimetres of it; the decoder then plans the route plus the chosen anchor."""
    frames = expert_frames("GiveWay", seeds=(0, 2))  # a roundabout, a right turn
    reach = {}
    for route_frame in (False, True):
        model = DeLLModel(TINY.replace(route_frame=route_frame))
        refit_trajectory_space(model, frames, torch.Generator().manual_seed(0), max_points=400)
        reach[route_frame] = float(model.trajectory_space.anchors()["means"].abs().reshape(-1, 10, 2)[..., 1].max())
    assert reach[False] > 5.0 and reach[True] < 0.5
