"""TSign: speed limits that change along the road, and a stop sign or a traffic light.

A two-way road (the ego lane and an oncoming lane with sparse traffic) with two or three speed
zones and, at a crossroads, either a stop sign (stand still within 6 m before the line, then
go) or a fixed-time traffic light (stop on red, and on yellow when there is room). The ego
features carry the current and next limit and the sign / light state; the BEV shows the
limit and active stop lines. Half of the routes have a lead vehicle that obeys the same rules.

Example:
    >>> import gymnasium as gym
    >>> import dell_rl
    >>> env = gym.make("dell/TSign-v0")
    >>> obs, info = env.reset(seed=0)
    >>> len(env.unwrapped.world.stop_lines)
    1
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dell_rl.envs.base import DrivingEnv
from dell_rl.envs.scenarios.roads import LANE_WIDTH, RoadBuilder
from dell_rl.world.agents import Agent
from dell_rl.world.path import DASHED, SOLID
from dell_rl.world.regulations import LIGHT, STOP_SIGN, StopLine, TrafficLight
from dell_rl.world.world import EgoPath, EgoVehicle, Flow, World


@dataclass(frozen=True)
class TSignConfig:
    """Knobs of TSign.

    Attributes:
        road_length: metres.
        speed_limits: the limits (m/s) zones draw from.
        zones: number of speed zones.
        line_distance: metres from the start to the stop line.
        light_probability: share of routes with a traffic light (else a stop sign).
        green, red: phase lengths (s); yellow lasts ``yellow``.
        lead_probability: share of routes with a lead vehicle.
        oncoming_headway: time gaps (s) of the oncoming traffic.
    """

    road_length: tuple[float, float] = (330.0, 400.0)
    speed_limits: tuple[float, ...] = (8.33, 11.11, 13.89, 16.67, 19.44)
    zones: tuple[int, int] = (2, 3)
    line_distance: tuple[float, float] = (140.0, 220.0)
    light_probability: float = 0.5
    green: tuple[float, float] = (6.0, 12.0)
    yellow: float = 3.0
    red: tuple[float, float] = (6.0, 12.0)
    lead_probability: float = 0.5
    oncoming_headway: tuple[float, float] = (4.0, 10.0)


class TSignEnv(DrivingEnv):
    ability = "TSign"

    def build_world(self, rng: np.random.Generator) -> World:
        cfg: TSignConfig = self.env_config.scenario
        length = float(rng.uniform(*cfg.road_length))
        line_s = float(rng.uniform(*cfg.line_distance))
        n_zones = int(rng.integers(cfg.zones[0], cfg.zones[1] + 1))
        bounds = np.sort(rng.uniform(40.0, length - 60.0, size=n_zones - 1))
        limits = [float(x) for x in rng.choice(cfg.speed_limits, size=n_zones)]
        for i in range(1, n_zones):  # consecutive zones differ
            while limits[i] == limits[i - 1]:
                limits[i] = float(rng.choice(cfg.speed_limits))
        zones = [(0.0, limits[0])] + [(float(b), v) for b, v in zip(bounds, limits[1:], strict=True)]

        rb = RoadBuilder(rng)
        (route,) = rb.straight_road("a", "b", (0.0, 0.0), length, 1, limits[0], speed_limits=zones, outer_lines=(DASHED, SOLID))
        (oncoming,) = rb.straight_road("c", "d", (length + 150.0, LANE_WIDTH), length + 150.0, 1, max(limits), heading=np.pi, outer_lines=(DASHED, SOLID))
        cross_x = line_s + 8.0  # the crossroads, drawn for the BEV (no cross traffic)
        rb.straight_road("e", "f", (cross_x - LANE_WIDTH / 2.0, -40.0), 84.0, 2, 13.9, heading=np.pi / 2.0)
        road = rb.road()
        v0 = limits[0]
        ego = EgoVehicle(road, route.position(10.0), 0.0, v0)
        road.vehicles.append(ego)
        if rng.random() < cfg.light_probability:
            light = TrafficLight(float(rng.uniform(*cfg.green)), cfg.yellow, float(rng.uniform(*cfg.red)))
            light = TrafficLight(light.green, light.yellow, light.red, float(rng.uniform(0.0, light.green + light.yellow + light.red)))
            line = StopLine(route, line_s, LIGHT, light)
        else:
            line = StopLine(route, line_s, STOP_SIGN)
        flow = Flow(oncoming, cfg.oncoming_headway, (10.0, 16.0))
        world = World(
            road, ego, route, rb.surfaces, [EgoPath(route)], rng,
            dt=1.0 / self.env_config.simulation_frequency, stop_lines=[line], flows=[flow],
            time_limit=length / (0.4 * np.mean(limits)) + 35.0, cruise_speed=max(limits),
        )
        world.populate_flow(flow)
        if rng.random() < cfg.lead_probability:
            s = 10.0 + v0 * float(rng.uniform(1.5, 3.0)) + 5.0
            world.add_agent(Agent(road, route, s, v0, desired_speed=max(limits), obeys_stops=True))
        return world
