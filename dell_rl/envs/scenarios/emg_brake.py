"""EmgBrake: a lead vehicle brakes hard to a stop, or a stalled vehicle / obstacle blocks the lane.

A straight three-lane road with side traffic. Either the vehicle ahead in the ego lane brakes
at 6–8 m/s² to a standstill, holds, and drives on; or a stalled car or a road-works obstacle
stands in the ego lane and the ego must stop and leave the lane through the side traffic.

Example:
    >>> import gymnasium as gym
    >>> import dell_rl
    >>> env = gym.make("dell/EmgBrake-v0")
    >>> obs, info = env.reset(seed=3)
    >>> sorted(obs)
    ['aux', 'expert', 'obs']
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dell_rl.envs.base import DrivingEnv
from dell_rl.envs.scenarios.roads import RoadBuilder
from dell_rl.world.agents import OBSTACLE, STALLED, Agent
from dell_rl.world.world import EgoPath, EgoVehicle, Flow, World


@dataclass(frozen=True)
class EmgBrakeConfig:
    """Knobs of EmgBrake (ranges are sampled uniformly per route).

    Attributes:
        road_length: metres of road.
        speed_limit: m/s on every lane.
        ego_speed: initial and cruise speed of the ego.
        lead_gap: initial bumper gap to the braking lead vehicle (s of headway).
        brake_time: when the lead starts braking (s).
        brake_decel: its deceleration (m/s²).
        brake_hold: how long it stands still (s).
        blocked_probability: share of routes with a stalled vehicle / obstacle instead.
        obstacle_distance: metres from the start to the blockage.
        side_headway: time gaps (s) of the side-lane traffic; larger is sparser.
        side_speed: speeds (m/s) of the side traffic.
    """

    road_length: tuple[float, float] = (260.0, 320.0)
    speed_limit: float = 25.0
    ego_speed: tuple[float, float] = (16.0, 22.0)
    lead_gap: tuple[float, float] = (1.2, 1.8)
    brake_time: tuple[float, float] = (2.0, 6.0)
    brake_decel: tuple[float, float] = (6.0, 8.0)
    brake_hold: tuple[float, float] = (1.5, 3.0)
    blocked_probability: float = 0.4
    obstacle_distance: tuple[float, float] = (110.0, 170.0)
    side_headway: tuple[float, float] = (2.0, 6.0)
    side_speed: tuple[float, float] = (15.0, 21.0)


class EmgBrakeEnv(DrivingEnv):
    ability = "EmgBrake"

    def build_world(self, rng: np.random.Generator) -> World:
        cfg: EmgBrakeConfig = self.env_config.scenario
        rb = RoadBuilder(rng)
        length = float(rng.uniform(*cfg.road_length))
        lanes = rb.straight_road("a", "b", (0.0, 0.0), length, 3, cfg.speed_limit)
        road = rb.road()
        ego_lane = int(rng.integers(3))
        v_ego = float(rng.uniform(*cfg.ego_speed))
        route = lanes[ego_lane]
        ego = EgoVehicle(road, route.position(10.0), 0.0, v_ego)
        road.vehicles.append(ego)
        flows = [
            Flow(lanes[i], cfg.side_headway, cfg.side_speed) for i in range(3) if i != ego_lane
        ]
        world = World(
            road, ego, route, rb.surfaces, [EgoPath(p) for p in lanes], rng,
            dt=1.0 / self.env_config.simulation_frequency, flows=flows,
            time_limit=length / (0.4 * v_ego) + 25.0, cruise_speed=v_ego,
        )
        for flow in flows:
            world.populate_flow(flow)
        if rng.random() < cfg.blocked_probability:
            s = float(rng.uniform(*cfg.obstacle_distance))
            if rng.random() < 0.5:
                world.add_agent(Agent(road, route, s, 0.0, kind=STALLED))
            else:
                world.add_agent(Agent(road, route, s, 0.0, kind=OBSTACLE, length=2.0, width=2.5))
        else:
            gap = v_ego * float(rng.uniform(*cfg.lead_gap)) + 4.0
            brake = (float(rng.uniform(*cfg.brake_time)), float(rng.uniform(*cfg.brake_decel)), float(rng.uniform(*cfg.brake_hold)))
            world.add_agent(Agent(road, route, 10.0 + gap + 5.0, v_ego, desired_speed=v_ego, brake_event=brake))
        # no side vehicle may start overlapping the ego
        for agent in list(world.agents):
            if agent.path is not route and abs(agent.s - 10.0) < 12.0:
                world.remove_agent(agent)
        return world
