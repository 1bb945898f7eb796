"""TorchRL envs of the five abilities for collection: ``GymEnv`` over the registered dell env.

:class:`EnvFactory` is a picklable callable (no lambdas, ``import dell_rl`` inside the call),
so it can be handed to the ``spawn`` workers of a multi-process collector. The env it builds:

- drives **training routes only**: every ``reset`` draws the next route of a fixed schedule,
  route index ``route_start, route_start + route_stride, ...`` and reset seed
  ``train_seeds(ability, 1, start=index)`` (the gymnasium wrapper :class:`TrainingRoutes`);
  workers of one collection get disjoint schedules (``route_start = first + worker``,
  ``route_stride = workers``), so no route is driven twice;
- carries the provenance keys of the contract: ``"task"`` (ability index), ``"episode"`` (the
  route index: unique within a task storage and across collection rounds) and ``"step"``
  (step within the episode), all int64 of shape ``[]``;
- is batched: ``envs`` sub-envs in one gymnasium ``SyncVectorEnv`` (batch ``[envs]``), each
  with its own route schedule, so every contract key has its contract shape per sub-env
  (scalars such as ``expert/target_speed`` are ``[envs]``, no squeeze needed).

Example:
    >>> from dell_rl.collectors.env_factory import EnvFactory
    >>> make = EnvFactory("Merge", {"observation": {"bev_size": 16, "max_objects": 4}}, envs=2)
    >>> env = make()
    >>> td = env.reset()
    >>> env.batch_size, env.observation_spec["expert", "target_speed"].shape
    (torch.Size([2]), torch.Size([2]))
    >>> td["task"].tolist(), td["episode"].tolist(), td["step"].tolist()
    ([2, 2], [0, 1], [0, 0])
    >>> env.close()
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from dell_rl.data import keys

__all__ = ["EnvFactory", "TrainingRoutes", "config_hash"]

def config_hash(env_config: Mapping | None) -> str:
    """A short stable hash of an env config (key order does not matter).

    Example:
        >>> config_hash({"a": 1, "b": [1, 2]}) == config_hash({"b": [1, 2], "a": 1})
        True
    """
    text = json.dumps(dict(env_config or {}), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


class TrainingRoutes(gym.Wrapper):
    """Resets on a fixed schedule of training routes and adds the provenance entries.

    Provenance: ``task``, ``episode`` (the route index), ``step``, and ``outcome`` (-1 while the
    episode runs; at its last step 1 if it ended in success, 0 otherwise — the collector reads
    it from ``("next", "outcome")``; it is not stored).

    Route ``k`` of the schedule has index ``route_start + k * route_stride`` and reset seed
    ``train_seeds(ability, 1, start=index)[0]`` — never an evaluation seed. A seed passed to
    ``reset`` is ignored (the schedule decides), so TorchRL's ``set_seed`` cannot leak
    evaluation routes in.

    Example:
        >>> import dell_rl, gymnasium as gym
        >>> from dell_rl.envs import env_id
        >>> env = TrainingRoutes(gym.make(env_id("Merge")), "Merge", route_start=3, route_stride=2)
        >>> obs, info = env.reset()
        >>> int(obs["episode"]), int(obs["step"]), info["route_seed"] - 2 * (1 << 26)
        (3, 0, 3)
        >>> int(env.reset()[0]["episode"])
        5
    """

    def __init__(self, env: gym.Env, ability: str, route_start: int = 0, route_stride: int = 1):
        super().__init__(env)
        if route_start < 0 or route_stride < 1:
            raise ValueError(f"route_start must be >= 0 and route_stride >= 1; got {route_start}, {route_stride}")
        self.ability = ability
        self.task = keys.task_id(ability)
        self.next_route = route_start
        self.route_stride = route_stride
        self.episode = -1
        self.t = 0
        scalar = spaces.Box(0, np.iinfo(np.int64).max, shape=(), dtype=np.int64)
        outcome = spaces.Box(-1, 1, shape=(), dtype=np.int64)
        self.observation_space = spaces.Dict(
            {**env.observation_space.spaces, keys.TASK: scalar, keys.EPISODE: scalar, keys.STEP: scalar,
             keys.OUTCOME: outcome}
        )

    def _provenance(self, obs: dict, outcome: int = -1) -> dict:
        return {
            **obs,
            keys.TASK: np.asarray(self.task, dtype=np.int64),
            keys.EPISODE: np.asarray(self.episode, dtype=np.int64),
            keys.STEP: np.asarray(self.t, dtype=np.int64),
            keys.OUTCOME: np.asarray(outcome, dtype=np.int64),
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        from dell_rl.envs.seeds import train_seeds

        self.episode = self.next_route
        self.next_route += self.route_stride
        self.t = 0
        route_seed = train_seeds(self.ability, 1, start=self.episode)[0]
        obs, info = self.env.reset(seed=route_seed, options=options)
        return self._provenance(obs), {**info, "route_seed": route_seed}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.t += 1
        outcome = int(bool(info.get("success", False))) if terminated or truncated else -1
        return self._provenance(obs, outcome), reward, terminated, truncated, info


class _RouteEnv:
    """Picklable maker of one ``TrainingRoutes`` env (a sub-env of the vector env)."""

    def __init__(self, ability: str, env_config: dict, route_start: int, route_stride: int):
        self.ability, self.env_config = ability, env_config
        self.route_start, self.route_stride = route_start, route_stride

    def __call__(self) -> TrainingRoutes:
        import dell_rl  # noqa: F401  (registers the envs inside spawned workers)
        from dell_rl.envs import env_id

        base = gym.make(env_id(self.ability), config=self.env_config)
        return TrainingRoutes(base, self.ability, self.route_start, self.route_stride)


class EnvFactory:
    """Picklable factory of the TorchRL collection env of one ability: ``envs`` sub-envs, batch ``[envs]``.

    Args:
        ability: one of :data:`~dell_rl.data.keys.ABILITIES`.
        env_config: the env's config dict (unknown keys raise when the env is built).
        route_start: index of the first training route of sub-env 0; sub-env ``i`` starts at
            ``route_start + i``.
        route_stride: step between the route indices of one sub-env (``>= envs``; default
            ``envs``, the whole collection's env count when several workers share a schedule).
        envs: sub-envs stepped in lockstep in one process.

    Calling it returns ``GymWrapper(SyncVectorEnv(...))`` with gymnasium's
    ``AutoresetMode.DISABLED``: TorchRL resets exactly the sub-envs that are done (a
    ``reset_mask``), so no step is spent on gymnasium's next-step autoreset. One TorchRL step
    then serves ``envs`` env steps: on Merge (2-core machine) the TorchRL ``Collector`` over one
    env ran 40 % below the raw gymnasium loop, over 8 envs 20-24 % below
    (``benchmarks/collect.py``'s ``collector_only``).
    """

    def __init__(self, ability: str, env_config: Mapping | None = None, route_start: int = 0,
                 route_stride: int | None = None, envs: int = 1):
        keys.task_id(ability)  # clear error for an unknown ability, before any worker starts
        if isinstance(envs, bool) or not isinstance(envs, int) or envs < 1:
            raise ValueError(f"envs must be an integer >= 1, got {envs!r}")
        route_stride = envs if route_stride is None else int(route_stride)
        if route_stride < envs:
            raise ValueError(f"route_stride ({route_stride}) must be >= envs ({envs}): sub-envs would share routes")
        self.ability = ability
        self.env_config = dict(env_config or {})
        self.route_start = int(route_start)
        self.route_stride = route_stride
        self.envs = envs

    def __repr__(self) -> str:
        return (f"{type(self).__name__}({self.ability!r}, route_start={self.route_start}, "
                f"route_stride={self.route_stride}, envs={self.envs})")

    def __call__(self):
        from torchrl.envs import GymWrapper

        makers = [_RouteEnv(self.ability, self.env_config, self.route_start + i, self.route_stride)
                  for i in range(self.envs)]
        vec = gym.vector.SyncVectorEnv(makers, autoreset_mode=gym.vector.AutoresetMode.DISABLED)
        return GymWrapper(vec)
