"""Closed-loop routes: reset each env on its route seed, drive the policy to the episode end.

:class:`LockstepRoutes` drives a list of routes on up to ``envs`` envs at once: every step it
stacks the observations of the routes still running into one TensorDict (batch ``[k]``), calls
the policy once (one batched model forward) and steps each env with its row of the actions; a
route that ends hands its env to the next route of the list. A policy that is not ``batched``
(:mod:`dell_rl.evaluation.policies`) is called once per row instead. :func:`run_route` drives
one route.

The observation handed to the policy is built from the env's nested numpy observation
(:func:`observation_tensordict` for one frame); its ``"task"`` entry is the ability's index in
:data:`~dell_rl.data.keys.ABILITIES` and ``"step"`` the step within the route.

Determinism: the global torch / numpy / ``random`` RNGs are seeded with each route's seed when
the route starts, the routes start in list order and every step's batch holds the running
routes in that order, so the records are a function of (policy, env config, routes, ``envs``).
With a deterministic policy a route's record is the same for any ``envs`` up to the float
rounding of a batched forward (a matrix product may sum in another order for another batch
size), which can tip a marginal decision.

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
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict

from dell_rl import envs as _envs
from dell_rl.control import WaypointController
from dell_rl.data import keys
from dell_rl.evaluation.policies import Policy, policy_actions
from dell_rl.evaluation.records import RouteRecord

__all__ = ["LockstepRoutes", "make_eval_env", "observation_batch", "observation_tensordict",
           "run_route", "PRIVILEGED_GROUPS"]

#: observation groups only a ``privileged`` policy sees
PRIVILEGED_GROUPS = ("expert", "aux")
#: ``info`` entries a dell env must give at the end of an episode
_END_INFO = ("route_completion", "driving_score", "success", "infraction_counts")
_SPEED = keys.EGO_FEATURES.index("speed")


def make_eval_env(ability: str, env_config: Mapping | None = None) -> gym.Env:
    """The registered dell env of ``ability`` with ``env_config``."""
    keys.task_id(ability)  # clear error for an unknown ability
    return gym.make(_envs.env_id(ability), config=dict(env_config or {}))


def _visible(obs: Mapping, privileged: bool) -> dict:
    return {k: v for k, v in obs.items() if privileged or k not in PRIVILEGED_GROUPS}


def observation_tensordict(obs: Mapping, task: int, step: int, privileged: bool) -> TensorDict:
    """The TensorDict (batch size ``[]``) of a nested numpy observation of a dell env.

    Groups in :data:`PRIVILEGED_GROUPS` are dropped unless ``privileged``; the tensors are
    copies (the env may reuse its arrays).
    """
    return observation_batch([obs], [task], [step], privileged)[0].clone()


def observation_batch(observations: Sequence[Mapping], tasks: Sequence[int], steps: Sequence[int],
                      privileged: bool) -> TensorDict:
    """One TensorDict (batch ``[k]``) of ``k`` nested numpy observations, stacked key by key."""

    def stack(items: Sequence[Mapping]) -> dict:
        first = items[0]
        return {k: stack([it[k] for it in items]) if isinstance(first[k], Mapping)
                else torch.from_numpy(np.stack([np.asarray(it[k]) for it in items])) for k in first}

    visible = [_visible(o, privileged) for o in observations]
    td = TensorDict(stack(visible), batch_size=[len(visible)])
    td[keys.TASK] = torch.tensor(list(tasks), dtype=torch.int64)
    td[keys.STEP] = torch.tensor(list(steps), dtype=torch.int64)
    return td


def _seed_everything(seed: int) -> None:
    """Seed the global RNGs a policy may draw from, so a route does not depend on the worker."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


@dataclass
class _Slot:
    """A route being driven: its place in the list, its env and where it stands."""

    position: int
    ability: str
    index: int
    seed: int
    env: gym.Env
    obs: Mapping
    steps: int = 0
    start: float = 0.0


class LockstepRoutes:
    """Drives routes on up to ``envs`` envs in lockstep (module docstring).

    Args:
        policy: the policy (see :mod:`dell_rl.evaluation.policies`).
        make_env: ``(ability, env_config) -> env``; envs are made on demand and reused.
        env_config: handed to ``make_env``.
        envs: routes driven at once (1 for a policy that is not ``batched`` and has a ``reset``).
        controller: turns a plan into an action (default :class:`WaypointController`).
    """

    def __init__(self, policy: Policy, make_env: EnvFactory = make_eval_env, env_config: Mapping | None = None,
                 envs: int = 1, controller: WaypointController | None = None) -> None:
        self.policy = policy
        self.make_env = make_env
        self.env_config = dict(env_config or {})
        self.privileged = bool(getattr(policy, "privileged", False))
        self.batched = bool(getattr(policy, "batched", False))
        self.has_memory = callable(getattr(policy, "reset", None)) and not self.batched
        self.envs = 1 if self.has_memory else max(1, int(envs))
        self.controller = controller if controller is not None else WaypointController()
        self._idle: dict[str, list[gym.Env]] = {}

    def _env(self, ability: str) -> gym.Env:
        idle = self._idle.setdefault(ability, [])
        return idle.pop() if idle else self.make_env(ability, self.env_config)

    def _start(self, position: int, job: tuple) -> _Slot:
        ability, index, seed = job
        _seed_everything(seed)
        if callable(getattr(self.policy, "reset", None)):
            self.policy.reset()
        env = self._env(ability)
        start = time.perf_counter()
        obs, _ = env.reset(seed=seed)
        return _Slot(position, ability, index, int(seed), env, obs, start=start)

    def _act(self, slots: list[_Slot]) -> np.ndarray:
        td = observation_batch([s.obs for s in slots], [keys.task_id(s.ability) for s in slots],
                               [s.steps for s in slots], self.privileged)
        speeds = np.array([float(np.asarray(s.obs["obs"]["ego"]).reshape(-1)[_SPEED]) for s in slots])
        try:
            with torch.no_grad():
                if self.batched:
                    out = self.policy(td)
                else:
                    out = torch.stack([self.policy(td[i].clone()) for i in range(len(slots))])
            actions = policy_actions(out, speeds, self.controller)
        except ValueError as err:
            s = slots[0]
            where = f"{s.ability} route seed {s.seed}, step {s.steps}" if len(slots) == 1 else \
                "routes " + ", ".join(f"{x.ability} seed {x.seed} step {x.steps}" for x in slots)
            raise ValueError(f"{where}: {err}") from err
        for s, a in zip(slots, actions, strict=True):
            if not np.all(np.isfinite(a)):
                raise ValueError(
                    f"{s.ability} route seed {s.seed}, step {s.steps}: the policy gave a non-finite "
                    f"action {a.tolist()}"
                )
        return actions

    def run(self, jobs: Sequence[tuple]) -> Iterator[tuple[int, RouteRecord]]:
        """Drive ``jobs`` (``(ability, index, seed)`` each); yields ``(position, record)`` as
        routes end (positions index ``jobs``)."""
        pending = list(enumerate(jobs))[::-1]
        running: list[_Slot] = []
        while pending or running:
            while pending and len(running) < self.envs:
                running.append(self._start(*pending.pop()))
            actions = self._act(running)
            still = []
            for slot, action in zip(running, actions, strict=True):
                slot.obs, _, terminated, truncated, info = slot.env.step(action)
                slot.steps += 1
                if terminated or truncated:
                    self._idle[slot.ability].append(slot.env)
                    yield slot.position, self._record(slot, info)
                else:
                    still.append(slot)
            running = still

    @staticmethod
    def _record(slot: _Slot, info: Mapping) -> RouteRecord:
        missing = [k for k in _END_INFO if k not in info]
        if missing:
            raise RuntimeError(
                f"{slot.ability} route seed {slot.seed}: the env ended the episode without {missing} in "
                "info; a dell env reports them at every episode end"
            )
        counts = {str(k): int(v) for k, v in info["infraction_counts"].items()}
        return RouteRecord(
            ability=slot.ability, index=slot.index, seed=slot.seed,
            route_completion=float(info["route_completion"]),
            driving_score=float(info["driving_score"]), success=bool(info["success"]),
            infraction_counts=dict(sorted(counts.items())), steps=slot.steps,
            wall_time=time.perf_counter() - slot.start,
        )

    def close(self) -> None:
        for envs in self._idle.values():
            for env in envs:
                env.close()
        self._idle.clear()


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
    runner = LockstepRoutes(policy, lambda _a, _c: env, controller=controller)
    ((_, record),) = list(runner.run([(ability, index, seed)]))
    return record


#: the signature of an env factory :func:`~dell_rl.evaluation.evaluate` accepts
EnvFactory = Callable[[str, "Mapping | None"], gym.Env]
