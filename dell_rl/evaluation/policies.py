"""Policies for closed-loop evaluation: the callable interface, the expert, a name registry.

A *policy* is any callable that takes the observation TensorDict of one frame (batch size
``[]``, keys of :mod:`dell_rl.data.keys`, torch tensors) and returns a TensorDict with either

- ``"action"``: float ``[2]``, (acceleration m/s², steering rad), sent to the env as is; or
- a plan: ``("model", "waypoints")`` float ``[10, 2]`` in the ego frame plus a target speed,
  given as ``("model", "target_speed_logits")`` float ``[S]`` over
  :data:`~dell_rl.data.keys.TARGET_SPEED_CLASSES` (the probability-weighted speed is used, as in
  TransFuser++) or as :data:`MODEL_TARGET_SPEED` = ``("model", "target_speed")``, a float
  scalar in m/s (it takes precedence over the logits when both are present). The plan is turned
  into an action by :class:`~dell_rl.control.WaypointController`, the same controller that
  drives the expert.

``"action"`` takes precedence over a plan. Optional attributes the evaluation honours:

- ``privileged`` (bool, default False): only a privileged policy sees the ``"expert"`` and
  ``"aux"`` entries; every other policy gets ``"obs"``, ``"task"`` and ``"step"`` only, so a
  learned policy cannot read the expert's labels by accident.
- ``batched`` (bool, default False): the policy also takes a batch ``[B]`` of frames of
  different routes and returns ``[B]`` outputs, row by row (no memory across calls), so the
  evaluation drives several routes in lockstep with one call per step
  (:class:`~dell_rl.evaluation.rollout.LockstepRoutes`). Every policy of this package is.
- ``reset()``: called before every route (for policies with memory; such a policy is not
  ``batched`` and drives one route at a time).

Policies with names are built by :func:`make_policy`; a later component adds its own with
:func:`register_policy` (e.g. a checkpoint loader).

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from dell_rl.evaluation.policies import make_policy, policy_action
    >>> policy = make_policy("expert")
    >>> td = TensorDict({"expert": {"action": torch.tensor([1.0, 0.1])}}, batch_size=[])
    >>> policy_action(policy(td), speed=5.0).tolist()
    [1.0, 0.10000000149011612]
    >>> straight = torch.stack([torch.arange(1.0, 11.0) * 2.5, torch.zeros(10)], dim=1)
    >>> plan = TensorDict({"model": {"waypoints": straight, "target_speed": torch.tensor(9.0)}}, [])
    >>> acc, steer = policy_action(plan, speed=5.0)
    >>> bool(acc > 0), float(steer)
    (True, 0.0)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from dell_rl.control import WaypointController
from dell_rl.data import keys

#: a float target speed (m/s) a policy may return instead of ``target_speed_logits``
MODEL_TARGET_SPEED = keys.MODEL_TARGET_SPEED

__all__ = [
    "MODEL_TARGET_SPEED",
    "Policy",
    "ExpertPolicy",
    "ExpertPlanPolicy",
    "policy_action",
    "policy_actions",
    "expected_speed",
    "register_policy",
    "make_policy",
    "available_policies",
]


@runtime_checkable
class Policy(Protocol):
    """A callable on the observation TensorDict that returns an action or a plan."""

    def __call__(self, td: TensorDictBase) -> TensorDictBase: ...


class ExpertPolicy:
    """The privileged expert: returns the env's ``("expert", "action")`` as ``"action"``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"expert": {"action": torch.tensor([-2.0, 0.0])}}, batch_size=[])
        >>> ExpertPolicy()(td)["action"].tolist()
        [-2.0, 0.0]
    """

    privileged = True
    batched = True

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        return TensorDict({keys.ACTION: td[keys.EXPERT_ACTION]}, batch_size=td.batch_size)

    def __repr__(self) -> str:
        return "ExpertPolicy()"


class ExpertPlanPolicy:
    """The expert's labels as a plan: its waypoints and its target speed (m/s).

    The plan goes through the same controller as a learned policy's plan, so this policy is the
    ceiling a learner that imitates the labels perfectly can reach.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"expert": {"waypoints": torch.zeros(10, 2),
        ...                             "target_speed": torch.tensor(7.5)}}, batch_size=[])
        >>> float(ExpertPlanPolicy()(td)["model", "target_speed"])
        7.5
    """

    privileged = True
    batched = True

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        return TensorDict(
            {keys.MODEL_WAYPOINTS: td[keys.EXPERT_WAYPOINTS],
             MODEL_TARGET_SPEED: td[keys.EXPERT_TARGET_SPEED].to(torch.float32)},
            batch_size=td.batch_size,
        )

    def __repr__(self) -> str:
        return "ExpertPlanPolicy()"


def expected_speed(logits: torch.Tensor) -> float:
    """Probability-weighted target speed (m/s) of target-speed class logits ``[S]``.

    Example:
        >>> import torch
        >>> logits = torch.full((10,), -1e9); logits[2] = 0.0; logits[4] = 0.0
        >>> expected_speed(logits)  # halfway between 6 and 12 m/s
        9.0
    """
    logits = torch.as_tensor(logits, dtype=torch.float32).reshape(-1)
    if logits.numel() != keys.NUM_SPEED_CLASSES:
        raise ValueError(
            f"{keys.MODEL_TARGET_SPEED_LOGITS} must have {keys.NUM_SPEED_CLASSES} entries "
            f"(one per keys.TARGET_SPEED_CLASSES), got shape {tuple(logits.shape)}"
        )
    probs = torch.softmax(logits, dim=0)
    return float(probs @ torch.from_numpy(keys.TARGET_SPEED_CLASSES))


def policy_action(
    output: TensorDictBase, speed: float, controller: WaypointController | None = None
) -> np.ndarray:
    """The env action ``[acceleration, steering]`` (float32) of a policy's output for one frame.

    Args:
        output: what the policy returned (see the module docstring for the accepted keys).
        speed: the ego speed (m/s), ``obs/ego[0]``, used by the controller for a plan.
        controller: turns a plan into an action; a default :class:`WaypointController` if None.

    Raises:
        ValueError: the output has neither an action nor a complete plan, or wrong shapes.
    """
    if not isinstance(output, TensorDictBase):
        raise ValueError(
            f"a policy must return a TensorDict, got {type(output).__name__}; "
            "see dell_rl.evaluation.policies for the accepted keys"
        )
    return policy_actions(output.unsqueeze(0), np.array([speed]), controller)[0]


def policy_actions(
    output: TensorDictBase, speeds, controller: WaypointController | None = None
) -> np.ndarray:
    """The env actions ``[B, 2]`` (float32) of a policy's output for a batch ``[B]`` of frames.

    Args:
        output: the policy's output, batch size ``[B]``.
        speeds: ``[B]`` ego speeds (m/s), used by the controller for a plan.
        controller: turns a plan into an action; a default :class:`WaypointController` if None.

    Raises:
        ValueError: the output has neither an action nor a complete plan, or wrong shapes.
    """
    if not isinstance(output, TensorDictBase):
        raise ValueError(
            f"a policy must return a TensorDict, got {type(output).__name__}; "
            "see dell_rl.evaluation.policies for the accepted keys"
        )
    speeds = np.asarray(speeds, dtype=np.float64).reshape(-1)
    n = len(speeds)
    present = set(output.keys(include_nested=True))

    def values(key, per_frame: tuple[int, ...], what: str) -> np.ndarray:
        val = output[key].detach().to(torch.float32).cpu()
        if val.numel() != n * int(np.prod(per_frame)):
            raise ValueError(f"policy {key!r} must have shape {per_frame} = {what}, got "
                             f"{tuple(val.shape[output.batch_dims:])}")
        return val.reshape(n, *per_frame).numpy()

    if keys.ACTION in present:
        return values(keys.ACTION, (2,), "(acceleration, steering)").astype(np.float32)
    if keys.MODEL_WAYPOINTS in present:
        waypoints = values(keys.MODEL_WAYPOINTS, (keys.NUM_WAYPOINTS, 2), "waypoints")
        if MODEL_TARGET_SPEED in present:
            target = values(MODEL_TARGET_SPEED, (), "a speed in m/s")
        elif keys.MODEL_TARGET_SPEED_LOGITS in present:
            logits = output[keys.MODEL_TARGET_SPEED_LOGITS].detach().to(torch.float32).cpu()
            if logits.shape[-1] != keys.NUM_SPEED_CLASSES:
                raise ValueError(
                    f"{keys.MODEL_TARGET_SPEED_LOGITS} must have {keys.NUM_SPEED_CLASSES} entries "
                    f"(one per keys.TARGET_SPEED_CLASSES), got shape {tuple(logits.shape)}"
                )
            target = np.array([expected_speed(row) for row in logits.reshape(n, -1)])
        else:
            raise ValueError(
                f"policy returned {keys.MODEL_WAYPOINTS} without a target speed: add "
                f"{keys.MODEL_TARGET_SPEED_LOGITS} ([{keys.NUM_SPEED_CLASSES}] logits) or "
                f"{MODEL_TARGET_SPEED} (float, m/s)"
            )
        controller = controller if controller is not None else WaypointController()
        return np.stack([controller(waypoints[i], target_speed=float(target[i]), speed=float(speeds[i]))
                         for i in range(n)]).astype(np.float32).reshape(n, 2)
    raise ValueError(
        "policy output has neither 'action' nor a plan "
        f"({keys.MODEL_WAYPOINTS} + {keys.MODEL_TARGET_SPEED_LOGITS} or {MODEL_TARGET_SPEED}); "
        f"it has keys {sorted(map(str, present))}"
    )


# --- registry --------------------------------------------------------------------------------
_REGISTRY: dict[str, Callable[..., Policy]] = {}


def register_policy(name: str, factory: Callable[..., Policy]) -> None:
    """Make ``make_policy(name, **kwargs)`` call ``factory(**kwargs)``.

    The factory must build a picklable policy (evaluation workers receive it by pickling).
    """
    if not name or not isinstance(name, str):
        raise ValueError(f"a policy name must be a non-empty string, got {name!r}")
    if name in _REGISTRY:
        raise ValueError(f"policy {name!r} is already registered")
    _REGISTRY[name] = factory


def available_policies() -> list[str]:
    """Names :func:`make_policy` accepts, sorted."""
    return sorted(_REGISTRY)


def make_policy(name: str, **kwargs) -> Policy:
    """The policy registered under ``name``, built with ``kwargs``.

    Example:
        >>> make_policy("expert")
        ExpertPolicy()
        >>> make_policy("nope")
        Traceback (most recent call last):
        ...
        ValueError: unknown policy 'nope'; choose one of expert, expert_plan
    """
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise ValueError(
            f"unknown policy {name!r}; choose one of {', '.join(available_policies())}"
        ) from None
    return factory(**kwargs)


register_policy("expert", ExpertPolicy)
register_policy("expert_plan", ExpertPlanPolicy)
