"""Overtake: a stopped or slow vehicle ahead; pass it via the oncoming lane, or the adjacent lane.

Most routes are a two-way road: the ego's lane is blocked by a parked car or a slow vehicle,
and the only way past is the oncoming lane, with oncoming traffic. The pass must fit between
oncoming vehicles (and be given up in time when it stops fitting). The other routes have a
second lane in the ego's direction with traffic of its own to merge into.

Example:
    >>> import gymnasium as gym
    >>> import dell_rl
    >>> env = gym.make("dell/Overtake-v0")
    >>> obs, info = env.reset(seed=0)
    >>> sorted({p.kind for p in env.unwrapped.world.ego_paths})
    ['lane', 'opposing']
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dell_rl.envs.base import DrivingEnv
from dell_rl.envs.scenarios.roads import LANE_WIDTH, RoadBuilder
from dell_rl.world.agents import STALLED, Agent
from dell_rl.world.path import DASHED, SOLID
from dell_rl.world.world import EgoPath, EgoVehicle, Flow, World


@dataclass(frozen=True)
class OvertakeConfig:
    """Knobs of Overtake.

    Attributes:
        road_length: metres.
        speed_limit: m/s.
        adjacent_probability: share of routes passing via a same-direction lane.
        parked_probability: share of routes whose blocker stands still (else drives slowly).
        blocker_distance: metres from the start to the blocker.
        slow_speed: speed (m/s) of a slow blocker.
        oncoming_headway: time gaps (s) of the oncoming traffic.
        oncoming_speed: its speeds (m/s).
        adjacent_headway: time gaps (s) of the traffic in the adjacent lane.
    """

    road_length: tuple[float, float] = (300.0, 380.0)
    speed_limit: float = 16.67
    adjacent_probability: float = 0.3
    parked_probability: float = 0.5
    blocker_distance: tuple[float, float] = (60.0, 110.0)
    slow_speed: tuple[float, float] = (3.0, 6.0)
    oncoming_headway: tuple[float, float] = (4.0, 14.0)
    oncoming_speed: tuple[float, float] = (11.0, 16.0)
    adjacent_headway: tuple[float, float] = (2.5, 6.0)


class OvertakeEnv(DrivingEnv):
    ability = "Overtake"

    def build_world(self, rng: np.random.Generator) -> World:
        cfg: OvertakeConfig = self.env_config.scenario
        length = float(rng.uniform(*cfg.road_length))
        limit = cfg.speed_limit
        rb = RoadBuilder(rng)
        adjacent = rng.random() < cfg.adjacent_probability
        if adjacent:
            own = rb.straight_road("a", "b", (0.0, 0.0), length, 2, limit, outer_lines=(SOLID, SOLID))
            route, other = own[0], own[1]
            ego_paths = [EgoPath(route, preferred=True), EgoPath(other)]
            flows = [Flow(other, cfg.adjacent_headway, (limit - 3.0, limit))]
        else:
            (route,) = rb.straight_road("a", "b", (0.0, 0.0), length, 1, limit, outer_lines=(DASHED, SOLID))
            # oncoming traffic enters out of sight, beyond the end of the route
            (oncoming,) = rb.straight_road("b", "a", (length + 150.0, LANE_WIDTH), length + 150.0, 1, limit, heading=np.pi, outer_lines=(DASHED, SOLID))
            ego_paths = [EgoPath(route, preferred=True), EgoPath(oncoming.reversed(name="oncoming"), kind="opposing")]
            flows = [Flow(oncoming, cfg.oncoming_headway, cfg.oncoming_speed)]
        road = rb.road()
        v0 = float(rng.uniform(0.7, 1.0)) * limit
        ego = EgoVehicle(road, route.position(10.0), 0.0, v0)
        road.vehicles.append(ego)
        world = World(
            road, ego, route, rb.surfaces, ego_paths, rng,
            dt=1.0 / self.env_config.simulation_frequency, flows=flows,
            time_limit=length / (0.35 * limit) + 60.0, cruise_speed=limit,
        )
        for flow in flows:
            world.populate_flow(flow)
        for agent in list(world.agents):  # nothing starts beside the ego
            if abs(agent.s - (length + 140.0 if agent.path is not route and not adjacent else 10.0)) < 15.0:
                world.remove_agent(agent)
        s_block = float(rng.uniform(*cfg.blocker_distance))
        if rng.random() < cfg.parked_probability:
            world.add_agent(Agent(road, route, s_block, 0.0, kind=STALLED))
        else:
            v = float(rng.uniform(*cfg.slow_speed))
            world.add_agent(Agent(road, route, s_block, v, desired_speed=v))
        return world
