"""Perturbed expert driving (noise injection, as in DART / CARLA's data collection).

An expert that always drives perfectly never shows a learner how to get *back* to the lane:
the recorded states all sit on the expert's path, and a policy trained on them drifts off it
with nothing in its data to steer it back (covariate shift). :class:`PerturbedExpert` executes
the expert's action with short steering bursts added now and then; the in-env expert labels
every visited state as usual, so the frames during and after a burst carry the recovery plan.
The stored ``action`` is what was executed, ``expert/action`` what the expert wanted.

Bursts are a pure function of ``(seed, episode, step)``: each window of ``window`` steps holds
a burst with probability ``probability``, starting at a random step of the window, lasting
``duration`` steps (uniform in the range) with a steering offset of random sign and magnitude
in ``steering`` (rad).

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from dell_rl.collectors.perturbation import Perturbation, PerturbedExpert
    >>> policy = PerturbedExpert(Perturbation(probability=1.0, window=10, duration=(10, 10)))
    >>> td = TensorDict({("expert", "action"): torch.zeros(10, 2), "episode": torch.zeros(10, dtype=torch.long),
    ...                  "step": torch.arange(10)}, [10])
    >>> steer = policy(td)["action"][:, 1]
    >>> bool((steer.abs() >= 0.05).any()), bool((steer.abs() <= 0.15).all())
    (True, True)
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from dell_rl.control import STEERING_RANGE
from dell_rl.data import keys
from dell_rl.data.sections import section_from_dict, section_to_dict

__all__ = ["Perturbation", "PerturbedExpert"]


@dataclass(frozen=True)
class Perturbation:
    """Steering bursts added to the expert's executed action (module docstring).

    Attributes:
        probability: chance that a window holds a burst (0 turns perturbation off).
        window: steps per window (10 Hz: 30 = 3 s).
        duration: (min, max) steps of a burst.
        steering: (min, max) absolute steering offset in rad.
        seed: seed of the draws (with the episode and step).
    """

    probability: float = 0.0
    window: int = 30
    duration: tuple[int, int] = (3, 8)
    steering: tuple[float, float] = (0.05, 0.15)
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 <= self.probability <= 1.0:
            raise ValueError(f"perturbation.probability must lie in [0, 1], got {self.probability}")
        lo, hi = self.duration
        if self.window < 1 or not 1 <= lo <= hi <= self.window:
            raise ValueError("perturbation needs 1 <= duration[0] <= duration[1] <= window")
        s_lo, s_hi = self.steering
        if not 0.0 <= s_lo <= s_hi <= STEERING_RANGE[1]:
            raise ValueError(f"perturbation.steering must satisfy 0 <= min <= max <= {STEERING_RANGE[1]}")

    @property
    def active(self) -> bool:
        return self.probability > 0 and self.steering[1] > 0

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | None) -> Perturbation:
        return section_from_dict(cls, values, "data.perturbation")

    def to_dict(self) -> dict:
        return section_to_dict(self)

    def matches(self, recorded: Mapping[str, Any] | None) -> bool:
        """Whether a storage whose ``meta["perturbation"]`` is ``recorded`` was collected with
        this setting (a storage from before the field existed counts as unperturbed)."""
        return (not self.active) if recorded is None else dict(recorded) == self.to_dict()

    def offset(self, episode: int, step: int) -> float:
        """The steering offset (rad) at ``step`` of ``episode`` (0 outside bursts)."""
        w, t = divmod(int(step), self.window)
        rng = np.random.default_rng([self.seed, int(episode), w])
        if rng.random() >= self.probability:
            return 0.0
        length = int(rng.integers(self.duration[0], self.duration[1] + 1))
        start = int(rng.integers(0, self.window - length + 1))
        size = rng.uniform(*self.steering) * (1.0 if rng.random() < 0.5 else -1.0)
        return float(size) if start <= t < start + length else 0.0


class PerturbedExpert(TensorDictModuleBase):
    """Reads ``expert/action``, ``episode``, ``step``; writes ``action`` = expert + burst."""

    def __init__(self, perturbation: Perturbation) -> None:
        super().__init__()
        self.perturbation = perturbation
        self.in_keys = [keys.EXPERT_ACTION, keys.EPISODE, keys.STEP]
        self.out_keys = [keys.ACTION]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        action = td.get(keys.EXPERT_ACTION).to(torch.float32).clone()
        ep = td.get(keys.EPISODE).reshape(-1).tolist()
        st = td.get(keys.STEP).reshape(-1).tolist()
        off = torch.tensor([self.perturbation.offset(e, s) for e, s in zip(ep, st, strict=True)],
                           dtype=torch.float32).reshape(action.shape[:-1])
        action[..., 1] = (action[..., 1] + off).clamp(*STEERING_RANGE)
        td.set(keys.ACTION, action)
        return td
