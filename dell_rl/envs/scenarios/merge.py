"""Merge: the ego starts on an on-ramp that ends and must merge into flowing traffic.

A two-lane highway with an on-ramp joining from the right into an acceleration lane that ends.
Highway traffic has priority and does not make room: the ego adapts its speed to a gap and
changes lane before the acceleration lane ends. Forcing a highway vehicle to brake harder than
3 m/s² while merging is failing to yield.

Example:
    >>> import gymnasium as gym
    >>> import dell_rl
    >>> env = gym.make("dell/Merge-v0")
    >>> obs, info = env.reset(seed=0)
    >>> [p.kind for p in env.unwrapped.world.ego_paths]
    ['ramp', 'lane', 'lane']
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import LineType, StraightLane

from dell_rl.envs.base import DrivingEnv
from dell_rl.envs.scenarios.roads import LANE_WIDTH, RoadBuilder
from dell_rl.world.path import DASHED, SOLID, Path
from dell_rl.world.world import EgoPath, EgoVehicle, Flow, World


@dataclass(frozen=True)
class MergeConfig:
    """Knobs of Merge.

    Attributes:
        highway_length: metres of highway.
        ramp_length: metres of the inclined ramp before the acceleration lane.
        accel_lane_length: metres of the acceleration lane (where merging is possible).
        speed_limit: m/s on the highway and ramp.
        ego_speed: initial speed (m/s) on the ramp.
        traffic_headway: time gaps (s) of the right-lane traffic; left lane is 1.5× sparser.
        traffic_speed: speeds (m/s) of the highway traffic.
    """

    highway_length: float = 420.0
    ramp_length: tuple[float, float] = (60.0, 90.0)
    accel_lane_length: tuple[float, float] = (150.0, 220.0)
    speed_limit: float = 22.22
    ego_speed: tuple[float, float] = (11.0, 15.0)
    traffic_headway: tuple[float, float] = (2.5, 6.0)
    traffic_speed: tuple[float, float] = (13.0, 19.0)


class MergeEnv(DrivingEnv):
    ability = "Merge"

    def build_world(self, rng: np.random.Generator) -> World:
        cfg: MergeConfig = self.env_config.scenario
        ramp_len = float(rng.uniform(*cfg.ramp_length))
        accel_len = float(rng.uniform(*cfg.accel_lane_length))
        merge_start = 120.0 + float(rng.uniform(0.0, 40.0))
        merge_end = merge_start + accel_len
        limit = cfg.speed_limit

        rb = RoadBuilder(rng)
        highway = rb.straight_road("a", "b", (0.0, 0.0), cfg.highway_length, 2, limit, outer_lines=(SOLID, DASHED))
        angle = np.deg2rad(9.0)
        y_acc = -LANE_WIDTH
        ramp_start = np.array([merge_start - ramp_len * np.cos(angle), y_acc - ramp_len * np.sin(angle)])
        ramp = StraightLane(ramp_start, [merge_start, y_acc], width=LANE_WIDTH, line_types=(LineType.CONTINUOUS, LineType.CONTINUOUS), speed_limit=limit)
        accel = StraightLane([merge_start, y_acc], [merge_end, y_acc], width=LANE_WIDTH, line_types=(LineType.STRIPED, LineType.CONTINUOUS), speed_limit=limit)
        i_ramp = rb.add("r", "m", ramp)
        i_acc = rb.add("m", "e", accel)
        ramp_path = rb.path([ramp, accel], [i_ramp, i_acc], lines=(DASHED, SOLID), speed_limits=[(0.0, limit)])
        # the route: down the ramp, along the acceleration lane, then on in the right lane
        after = highway[0].points[highway[0].points[:, 0] > merge_end + 10.0]
        route = Path(np.concatenate([ramp_path.points[ramp_path.points[:, 0] < merge_end - 30.0], after]), speed_limits=[(0.0, limit)])
        road = rb.road()
        v0 = float(rng.uniform(*cfg.ego_speed))
        ego = EgoVehicle(road, ramp_path.position(5.0), float(ramp_path.heading(5.0)), v0)
        road.vehicles.append(ego)
        h = cfg.traffic_headway
        flows = [
            Flow(highway[0], h, cfg.traffic_speed, priority=True),
            Flow(highway[1], (1.5 * h[0], 1.5 * h[1]), (cfg.traffic_speed[0] + 2.0, cfg.traffic_speed[1] + 3.0), priority=True),
        ]
        s_merge_start = float(route.project(np.array([merge_start, y_acc]))[0][0])
        world = World(
            road, ego, route, rb.surfaces,
            [EgoPath(ramp_path, kind="ramp", end_s=ramp_path.length), EgoPath(highway[0], preferred=True), EgoPath(highway[1])],
            rng, dt=1.0 / self.env_config.simulation_frequency, flows=flows,
            time_limit=route.length / 8.0 + 40.0, cruise_speed=limit,
            yield_zones=[(s_merge_start - 10.0, s_merge_start + accel_len + 20.0)],
        )
        for flow in flows:
            world.populate_flow(flow)
        return world
