"""A tiny fake env that follows the dell env contract, for tests of the evaluation machinery.

The evaluation results that matter are tested on the real registered envs (test_evaluate.py).
"""

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class TinyEnv(gym.Env):
    """A 1-D road of 20 m; the route is complete when the ego has driven it."""

    observation_space = spaces.Dict({
        "obs": spaces.Dict({"ego": spaces.Box(-np.inf, np.inf, (12,), np.float32)}),
        "expert": spaces.Dict({"action": spaces.Box(-8, 4, (2,), np.float32)}),
        "aux": spaces.Dict({"boxes_mask": spaces.MultiBinary(4)}),
    })
    action_space = spaces.Box(np.array([-8, -0.7], np.float32), np.array([4, 0.7], np.float32))

    def __init__(self, end_info=True):
        self.end_info = end_info

    def obs(self):
        ego = np.zeros(12, np.float32)
        ego[0] = self.v
        return {"obs": {"ego": ego}, "expert": {"action": np.array([2.0, 0.0], np.float32)},
                "aux": {"boxes_mask": np.zeros(4, bool)}}

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.v, self.t = 0.0, float(self.np_random.uniform(2, 6)), 0
        return self.obs(), {}

    def step(self, action):
        self.v = max(0.0, self.v + 0.1 * float(action[0]))
        self.x += 0.1 * self.v
        self.t += 1
        done = self.x >= 20.0
        info = {"infractions": []}
        if done and self.end_info:
            info |= {"route_completion": 100.0, "driving_score": 100.0, "success": True,
                     "infraction_counts": {}}
        return self.obs(), 0.0, done, self.t >= 200, info


def make_tiny_env(ability, env_config=None):
    """An env factory for ``evaluate(make_env=...)``."""
    return TinyEnv()


def make_dying_env(ability, env_config=None):
    """An env factory whose worker process dies on the spot (as a killed or OOM worker does)."""
    import os

    os._exit(3)


def make_probing_env(ability, env_config=None):
    """:func:`make_tiny_env` that first writes, to ``env_config["probe_dir"]``, what the worker
    process it runs in looks like (its pid and parent, its threads, whether the model modules
    were imported before this factory ran; the ``"expert"`` policy needs none of them)."""
    import json
    import os
    import sys

    import torch

    probe = {"pid": os.getpid(), "parent": os.getppid(), "torch_threads": torch.get_num_threads(),
             "omp": os.environ.get("OMP_NUM_THREADS"), "preloaded": "dell_rl.modules.policy" in sys.modules}
    with open(os.path.join(env_config["probe_dir"], f"{os.getpid()}.json"), "w") as f:
        json.dump(probe, f)
    return TinyEnv()


class ManyTensorsExpert:
    """The expert policy carrying ``n`` tensors (a DeLL policy of the demo config has 307 tensor
    storages): more than the 253 file descriptors a forkserver passes to a worker at once."""

    privileged = True
    batched = True

    def __init__(self, n: int):
        import torch

        self.tensors = [torch.full((2,), float(i)) for i in range(n)]

    def __call__(self, td):
        from dell_rl.evaluation import ExpertPolicy

        return ExpertPolicy()(td)
