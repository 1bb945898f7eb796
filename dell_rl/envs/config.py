"""Typed env configuration: the knobs shared by every ability and each scenario's own.

``gymnasium.make("dell/Merge-v0", config={...})`` takes a nested dict; unknown keys are rejected
with the list of valid ones, so a typo never silently does nothing.

Example:
    >>> from dell_rl.envs.config import EnvConfig
    >>> cfg = EnvConfig.from_dict("Merge", {"scenario": {"traffic_headway": [1.5, 3.0]}})
    >>> cfg.scenario.traffic_headway
    (1.5, 3.0)
    >>> EnvConfig.from_dict("Merge", {"polcy_frequency": 5})
    Traceback (most recent call last):
    ...
    ValueError: unknown env config key 'polcy_frequency'; valid keys: policy_frequency, simulation_frequency, observation, confounders, reference_observation, expert_labels, scenario, expert
"""

from __future__ import annotations

import dataclasses
import numbers
from dataclasses import dataclass, field
from typing import Any

from dell_rl.data.keys import ObservationSpec

#: the confounders that perturb what the sensors report (the shift study scales these)
SENSOR_NOISE: tuple[str, ...] = ("bev_noise", "object_noise", "object_dropout", "position_jitter")


@dataclass(frozen=True)
class Confounders:
    """Sensor confounders, seeded per episode (the paper's sensor noise / environment changes).

    All off by default. Labels (expert plan, aux targets) are never perturbed.

    Attributes:
        bev_noise: std of Gaussian noise added to the BEV raster (then clipped to [0, 1]).
        object_noise: std (m, m/s) of Gaussian noise on object positions and velocities.
        object_dropout: probability that an object is missing from the list in a frame.
        position_jitter: std (m) of a per-episode offset of the whole BEV / object frame.
        brake_cue: a spurious cue: a square (:data:`~dell_rl.envs.confounders.BRAKE_CUE_PIXELS`
            pixels a side) lit in the top-left corner of the BEV ``stop`` channel. Where the env
            labels its frames with the expert (collection, DAgger rounds) the cue is lit exactly
            when the expert decelerates harder than ``brake_cue_threshold``, so it predicts the
            label perfectly; where it does not (closed-loop evaluation) it is lit at random, on
            ``brake_cue_rate`` of the steps (0.15: at the default threshold the expert brakes on
            15 % of the cpu config's EmgBrake frames). A policy that learned the cue instead of
            the cause brakes at random there. The square shows the cue alone (dark when it is
            not lit, whatever the raster held there).
        brake_cue_threshold: deceleration (m/s², > 0) of the expert's action that lights the cue.
        brake_cue_rate: chance per step that the cue is lit without expert labels (in [0, 1]).
    """

    bev_noise: float = 0.0
    object_noise: float = 0.0
    object_dropout: float = 0.0
    position_jitter: float = 0.0
    brake_cue: bool = False
    brake_cue_threshold: float = 1.0
    brake_cue_rate: float = 0.15

    def __post_init__(self) -> None:
        for name in SENSOR_NOISE:
            v = getattr(self, name)
            if not _is_number(v):
                raise ValueError(f"confounders.{name} must be a number; got {v!r}")
            if not 0.0 <= v or (name == "object_dropout" and v > 1.0):
                raise ValueError(f"confounders.{name} must be >= 0 (dropout <= 1); got {v}")
        if not isinstance(self.brake_cue, bool):
            raise ValueError(f"confounders.brake_cue must be true or false; got {self.brake_cue!r}")
        t, r = self.brake_cue_threshold, self.brake_cue_rate
        if not _is_number(t) or not t > 0:
            raise ValueError(f"confounders.brake_cue_threshold must be a deceleration > 0 (m/s²); got {t!r}")
        if not _is_number(r) or not 0.0 <= r <= 1.0:
            raise ValueError(f"confounders.brake_cue_rate must be a probability in [0, 1]; got {r!r}")

    @property
    def sensor_noise(self) -> bool:
        """Whether any of :data:`SENSOR_NOISE` is on."""
        return any(getattr(self, name) > 0 for name in SENSOR_NOISE)

    @property
    def active(self) -> bool:
        return self.sensor_noise or self.brake_cue


@dataclass(frozen=True)
class EnvConfig:
    """Config of one ability's env.

    Attributes:
        policy_frequency: decisions per second (the paper's 10 Hz).
        simulation_frequency: physics frames per second (a multiple of the policy rate).
        observation: sizes of the observation (:class:`~dell_rl.data.keys.ObservationSpec`).
        confounders: optional sensor noise (:class:`Confounders`).
        reference_observation: observe with highway-env's default ``Kinematics`` observation
            and skip our observation and expert (only for the speed benchmark).
        expert_labels: plan with the expert at every step and put its labels (the ``expert``
            group) into the observation. Closed-loop evaluation of a learned policy, which
            never sees them, turns this off: the expert is about a third of a step's cost.
        scenario: the ability's own knobs (see its scenario module).
        expert: scalar settings of the env's :class:`~dell_rl.expert.ExpertPlanner` (e.g.
            ``{"line_setback": 2.0}``); its defaults where absent. They change the labels, so a
            storage collected with them has another config hash.
    """

    policy_frequency: int = 10
    simulation_frequency: int = 10
    observation: ObservationSpec = field(default_factory=ObservationSpec)
    confounders: Confounders = field(default_factory=Confounders)
    reference_observation: bool = False
    expert_labels: bool = True
    scenario: Any = None
    expert: dict = field(default_factory=dict)

    @classmethod
    def from_dict(cls, ability: str, data: dict | None) -> EnvConfig:
        from dell_rl.envs.scenarios import scenario_config_class

        data = dict(data or {})
        _check_keys("env config", data, cls)
        kw: dict[str, Any] = {}
        for key, value in data.items():
            if key == "observation":
                _check_keys("env config observation", value, ObservationSpec)
                kw[key] = ObservationSpec(**value)
            elif key == "confounders":
                _check_keys("env config confounders", value, Confounders)
                kw[key] = Confounders(**value)
            elif key == "expert":
                kw[key] = _expert_settings(value)
            elif key != "scenario":
                kw[key] = value
        scenario_cls = scenario_config_class(ability)
        scenario = data.get("scenario", {}) or {}
        _check_keys(f"{ability} scenario config", scenario, scenario_cls)
        kw["scenario"] = scenario_cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in scenario.items()})
        cfg = cls(**kw)
        for name in ("policy_frequency", "simulation_frequency"):
            v = getattr(cfg, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
                raise ValueError(f"{name} must be a positive integer; got {v!r}")
        obs = cfg.observation
        for name in ("bev_size", "semantic_stride", "max_objects"):
            v = getattr(obs, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
                raise ValueError(f"observation.{name} must be a positive integer; got {v!r}")
        if not obs.bev_resolution > 0 or not 0 <= obs.bev_behind:
            raise ValueError(
                f"observation.bev_resolution must be > 0 and bev_behind >= 0; got "
                f"{obs.bev_resolution!r}, {obs.bev_behind!r}"
            )
        if obs.semantic_stride > obs.bev_size:
            raise ValueError(f"observation.semantic_stride ({obs.semantic_stride}) exceeds bev_size ({obs.bev_size})")
        if cfg.simulation_frequency % cfg.policy_frequency:
            raise ValueError(
                f"simulation_frequency ({cfg.simulation_frequency}) must be a multiple of "
                f"policy_frequency ({cfg.policy_frequency})"
            )
        return cfg

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _expert_settings(value: Any) -> dict:
    """The ``expert`` section: names of the planner's scalar settings and numbers."""
    from dell_rl.expert import ExpertPlanner

    scalar = {f.name for f in dataclasses.fields(ExpertPlanner) if f.type in ("float", float)}
    if not isinstance(value, dict):
        raise ValueError(f"env config expert must be a mapping of planner settings; got {value!r}")
    unknown = sorted(set(value) - scalar)
    if unknown:
        raise ValueError(f"unknown env config expert setting(s) {unknown}; valid: {', '.join(sorted(scalar))}")
    for k, v in value.items():
        if not _is_number(v):
            raise ValueError(f"env config expert.{k} must be a number; got {v!r}")
    return {k: float(v) for k, v in value.items()}


def _is_number(v: Any) -> bool:
    """A real number that is not a bool (YAML's ``true`` is not a strength)."""
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def _check_keys(what: str, data: Any, cls) -> None:
    if not isinstance(data, dict):
        raise TypeError(f"{what} must be a dict, got {type(data).__name__}")
    valid = [f.name for f in dataclasses.fields(cls)]
    for key in data:
        if key not in valid:
            raise ValueError(f"unknown {what} key {key!r}; valid keys: {', '.join(valid)}")
