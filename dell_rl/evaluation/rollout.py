"""One closed-loop route: reset the env on the route seed, drive the policy to the episode end.

The observation handed to the policy is a TensorDict of batch size ``[]`` built from the env's
nested numpy observation (:func:`observation_tensordict`); its ``"task"`` entry is the ability's
index in :data:`~dell_rl.data.keys.ABILITIES` and ``"step"`` the step within the route.

Example:
    >>> import numpy as np
    >>> from dell_rl.evaluation.rollout import observation_tensordict
    >>> obs = {"obs": {"ego": np.zeros(12, np.float32)},
    ...        "expert": {"action": np.zeros(2, np.float32)}}
    >>> td = observation_tensordict(obs, task=2, step=0, privileged=False)
    >>> sorted(map(str, td.keys(include_nested=True, leaves_only=True)))
    ["('obs', 'ego')", 'step', 'task']
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable, Mapping

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict

from dell_rl import envs as _envs
from dell_rl.control import WaypointController
from dell_rl.data import keys
from dell_rl.evaluation.policies import Policy, policy_action
from dell_rl.evaluation.records import RouteRecord

__all__ = ["make_eval_env", "observation_tensordict", "run_route", "PRIVILEGED_GROUPS"]

#: observation groups only a ``privileged`` policy sees
PRIVILEGED_GROUPS = ("expert", "aux")
#: ``info`` entries a dell env must give at the end of an episode
_END_INFO = ("route_completion", "driving_score", "success", "infraction_counts")


def make_eval_env(ability: str, env_config: Mapping | None = None) -> gym.Env:
    """The registered dell env of ``ability`` with ``env_config``."""
    keys.task_id(ability)  # clear error for an unknown ability
    return gym.make(_envs.env_id(ability), config=dict(env_config or {}))


def _to_tensor(x) -> torch.Tensor:
    return torch.from_numpy(np.array(x, copy=True))


def observation_tensordict(obs: Mapping, task: int, step: int, privileged: bool) -> TensorDict:
    """The TensorDict (batch size ``[]``) of a nested numpy observation of a dell env.

    Groups in :data:`PRIVILEGED_GROUPS` are dropped unless ``privileged``.
    """

    def convert(d: Mapping) -> dict:
        return {k: convert(v) if isinstance(v, Mapping) else _to_tensor(v) for k, v in d.items()}

    groups = {
        k: v for k, v in obs.items() if privileged or k not in PRIVILEGED_GROUPS
    }
    td = TensorDict(convert(groups), batch_size=[])
    td[keys.TASK] = torch.tensor(task, dtype=torch.int64)
    td[keys.STEP] = torch.tensor(step, dtype=torch.int64)
    return td


def _seed_everything(seed: int) -> None:
    """Seed the global RNGs a policy may draw from, so a route does not depend on the worker."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def run_route(
    policy: Policy,
    env: gym.Env,
    ability: str,
    seed: int,
    index: int = 0,
    controller: WaypointController | None = None,
) -> RouteRecord:
    """Drive ``policy`` on route ``seed`` of ``env`` until the episode ends.

    The global torch / numpy / ``random`` RNGs are seeded with ``seed`` first and
    ``policy.reset()`` is called if the policy has one, so the route's outcome depends only on
    (policy, env config, seed). The policy runs under ``torch.no_grad()``.

    Raises:
        ValueError: the policy returned an unusable or non-finite action.
        RuntimeError: the env ended an episode without the scoring entries in ``info``.
    """
    controller = controller if controller is not None else WaypointController()
    privileged = bool(getattr(policy, "privileged", False))
    task = keys.task_id(ability)
    _seed_everything(seed)
    if callable(getattr(policy, "reset", None)):
        policy.reset()
    start = time.perf_counter()
    obs, info = env.reset(seed=seed)
    steps = 0
    while True:
        td = observation_tensordict(obs, task=task, step=steps, privileged=privileged)
        with torch.no_grad():
            out = policy(td)
        speed = float(np.asarray(obs["obs"]["ego"]).reshape(-1)[0])
        try:
            action = np.asarray(policy_action(out, speed=speed, controller=controller), np.float32)
        except ValueError as err:
            raise ValueError(f"{ability} route seed {seed}, step {steps}: {err}") from err
        if not np.all(np.isfinite(action)):
            raise ValueError(
                f"{ability} route seed {seed}, step {steps}: the policy gave a non-finite "
                f"action {action.tolist()}"
            )
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
        if terminated or truncated:
            break
    wall = time.perf_counter() - start
    missing = [k for k in _END_INFO if k not in info]
    if missing:
        raise RuntimeError(
            f"{ability} route seed {seed}: the env ended the episode without {missing} in info; "
            "a dell env reports them at every episode end"
        )
    counts = {str(k): int(v) for k, v in info["infraction_counts"].items()}
    return RouteRecord(
        ability=ability,
        index=index,
        seed=int(seed),
        route_completion=float(info["route_completion"]),
        driving_score=float(info["driving_score"]),
        success=bool(info["success"]),
        infraction_counts=dict(sorted(counts.items())),
        steps=steps,
        wall_time=wall,
    )


#: the signature of an env factory :func:`~dell_rl.evaluation.evaluate` accepts
EnvFactory = Callable[[str, "Mapping | None"], gym.Env]
