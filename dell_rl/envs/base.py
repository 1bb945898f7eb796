"""The gymnasium env shared by the five abilities, on highway-env's :class:`AbstractEnv`.

Each ability subclasses :class:`DrivingEnv` with a scenario builder that draws a route from the
reset seed. A step applies the continuous action ``[acceleration (m/s²), steering (rad)]``
(out-of-range values are clipped to :data:`~dell_rl.control.ACCELERATION_RANGE` /
:data:`~dell_rl.control.STEERING_RANGE`; NaN/inf or a wrong shape raise ``ValueError``),
advances the world, scores infractions and returns the observation of the TensorDict contract
with the expert's labels for the new state computed inside the env (so collectors in worker
processes and DAgger get them for any state).

``info`` carries ``"infractions"`` (this step's) every step and, at the end of an episode,
``"route_completion"`` and ``"driving_score"`` (percent), ``"success"`` and
``"infraction_counts"``.

The reward is the route progress of the step (fraction of the route) minus ``1 - penalty``
for each infraction, so its episode sum tracks the driving score.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.observation import observation_factory

from dell_rl.control import ACCELERATION_RANGE, STEERING_RANGE
from dell_rl.data import keys
from dell_rl.envs.config import EnvConfig
from dell_rl.envs.confounders import ConfounderSampler
from dell_rl.envs.observation import ObservationBuilder
from dell_rl.envs.scoring import PENALTIES, InfractionMonitor
from dell_rl.expert.planner import ExpertPlanner
from dell_rl.world.world import World

ACTION_LOW = np.array([ACCELERATION_RANGE[0], STEERING_RANGE[0]], dtype=np.float32)
ACTION_HIGH = np.array([ACCELERATION_RANGE[1], STEERING_RANGE[1]], dtype=np.float32)


def observation_space(spec: keys.ObservationSpec, expert_labels: bool = True) -> spaces.Dict:
    """The nested gymnasium space of the contract: ``{"obs": ..., "expert": ..., "aux": ...}``
    (without the ``expert`` group when ``expert_labels`` is off)."""
    shapes, dtypes = spec.shapes(), spec.dtypes()
    bounds = {
        keys.OBS_BEV: (0, keys.BEV_SCALE),
        keys.EXPERT_TARGET_SPEED: (0.0, np.inf),
        keys.EXPERT_ACTION: (ACTION_LOW, ACTION_HIGH),
        keys.AUX_BEV_SEMANTIC: (0, len(keys.BEV_SEMANTIC_CLASSES) - 1),
        keys.AUX_BOXES_MASK: (0, 1),
    }
    groups: dict[str, dict[str, spaces.Space]] = {}
    for key, shape in shapes.items():
        if key[0] == "expert" and not expert_labels:
            continue
        low, high = bounds.get(key, (-np.inf, np.inf))
        groups.setdefault(key[0], {})[key[1]] = spaces.Box(low, high, shape=shape, dtype=dtypes[key])
    return spaces.Dict({g: spaces.Dict(v) for g, v in groups.items()})


class DrivingEnv(AbstractEnv):
    """Base class of the ability envs. Subclasses set ``ability`` and implement :meth:`build_world`.

    Args:
        config: a nested dict for :class:`~dell_rl.envs.config.EnvConfig` (unknown keys raise).
        render_mode: ``None`` or ``"rgb_array"`` (highway-env's renderer; not used by training).
    """

    ability: str = ""
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, config: dict | None = None, render_mode: str | None = None):
        self.env_config = EnvConfig.from_dict(self.ability, config)
        self.obs_builder = ObservationBuilder(self.env_config.observation)
        spec = self.env_config.observation
        self.expert = ExpertPlanner(perception=(spec.object_range, spec.max_objects), **self.env_config.expert)
        self.confounders = ConfounderSampler(self.env_config.confounders, self.env_config.observation.bev_resolution)
        self.world: World | None = None
        self.monitor: InfractionMonitor | None = None
        self.plan = None
        hw = {
            "simulation_frequency": self.env_config.simulation_frequency,
            "policy_frequency": self.env_config.policy_frequency,
            "action": {"type": "ContinuousAction"},
            "observation": {"type": "Kinematics"},
        }
        # AbstractEnv.__init__ calls reset() without a seed; skip it, so that no world exists
        # (and step() refuses) until the user's own first reset().
        self._constructing = True
        super().__init__(config=hw, render_mode=render_mode)
        self._constructing = False

    # --- spaces ------------------------------------------------------------------------------
    def define_spaces(self) -> None:
        self.action_space = spaces.Box(ACTION_LOW, ACTION_HIGH, dtype=np.float32)
        if self.env_config.reference_observation:
            self.observation_type = observation_factory(self, self.config["observation"])
            self.observation_space = self.observation_type.space()
        else:
            self.observation_space = observation_space(self.env_config.observation, self.env_config.expert_labels)

    # --- scenario ----------------------------------------------------------------------------
    def build_world(self, rng: np.random.Generator) -> World:
        raise NotImplementedError(f"{type(self).__name__} must implement build_world(rng)")

    # --- gymnasium API -----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if getattr(self, "_constructing", False):
            return None
        gym.Env.reset(self, seed=seed)
        episode_rng = np.random.default_rng(self.np_random.integers(2**63))
        confounder_rng = np.random.default_rng(self.np_random.integers(2**63))
        self.world = self.build_world(episode_rng)
        self.road = self.world.road
        self.controlled_vehicles = [self.world.ego]
        self.time = self.steps = 0
        self.done = False
        self.monitor = InfractionMonitor(self.world)
        self.confounders.reset(confounder_rng)
        if self.env_config.reference_observation:
            self.define_spaces()
        else:
            self.obs_builder.reset(self.world)
        return self._observe(), {"infractions": []}

    def step(self, action):
        if self.world is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (2,):
            raise ValueError(f"action must be [acceleration, steering]; got shape {np.shape(action)}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite; got {a.tolist()}")
        a = np.minimum(np.maximum(a, ACTION_LOW), ACTION_HIGH)
        world, monitor = self.world, self.monitor
        s_before = world.max_route_s
        infractions: list[str] = []
        for _ in range(self.env_config.simulation_frequency // self.env_config.policy_frequency):
            infractions += monitor.update(world.step(a))
            if monitor.ended_by or world.route_done():
                break
        self.steps += 1
        self.time = world.time
        terminated = bool(monitor.ended_by or world.route_done())
        truncated = bool(not terminated and world.timed_out())
        if truncated:
            monitor.timeout()
            infractions.append("timeout")
        reward = (world.max_route_s - s_before) / world.route.length
        reward -= sum(1.0 - PENALTIES[name] for name in infractions)
        info: dict = {"infractions": infractions}
        if terminated or truncated:
            info.update(monitor.summary())
        return self._observe(), float(reward), terminated, truncated, info

    def _observe(self):
        if self.env_config.reference_observation:
            return self.observation_type.observe()
        obs = self.obs_builder.build(self.world)
        if self.env_config.expert_labels:
            self.plan = self.expert.plan(self.world)
            obs[keys.EXPERT_WAYPOINTS] = self.plan.waypoints
            obs[keys.EXPERT_TARGET_SPEED] = np.asarray(self.plan.target_speed, dtype=np.float32)
            obs[keys.EXPERT_ACTION] = self.plan.action
        obs = self.confounders.apply(obs)
        nested: dict[str, dict[str, np.ndarray]] = {}
        for (group, name), value in obs.items():
            nested.setdefault(group, {})[name] = value
        return nested

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return super().render()
