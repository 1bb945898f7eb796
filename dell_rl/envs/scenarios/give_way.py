"""GiveWay: the ego on the minor road of a junction must yield to priority traffic.

A crossroads: the major road carries two-way priority traffic; the ego approaches on the
minor road to a give-way line and goes straight on, turns right (joining the near lane) or
turns left (crossing it and joining the far one). Entering a conflict while a priority
vehicle's predicted occupancy overlaps is not yielding; making one brake harder than
3 m/s² counts as the ``fail_to_yield`` infraction.

Example:
    >>> import gymnasium as gym
    >>> import dell_rl
    >>> env = gym.make("dell/GiveWay-v0")
    >>> obs, info = env.reset(seed=0)
    >>> len(env.unwrapped.world.give_ways)
    1
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import CircularLane, LineType, StraightLane

from dell_rl.envs.base import DrivingEnv
from dell_rl.envs.scenarios.roads import LANE_WIDTH, RoadBuilder
from dell_rl.world.path import DASHED, NONE, SOLID, Path
from dell_rl.world.regulations import GiveWay, find_conflict
from dell_rl.world.world import EgoPath, EgoVehicle, Flow, World

STRAIGHT, RIGHT, LEFT = "straight", "right", "left"
_BOX = 12.0  # half size of the junction: turns start and end this far from its centre
_NONE = (LineType.NONE, LineType.NONE)


@dataclass(frozen=True)
class GiveWayConfig:
    """Knobs of GiveWay.

    Attributes:
        manoeuvres: the ego's choices at the junction, drawn uniformly.
        approach_length: metres of minor road before the give-way line.
        speed_limit: m/s on both roads.
        turn_speed: m/s through the junction.
        traffic_headway: time gaps (s) of the priority traffic, per direction.
        traffic_speed: its speeds (m/s).
    """

    manoeuvres: tuple[str, ...] = (STRAIGHT, RIGHT, LEFT)
    approach_length: tuple[float, float] = (50.0, 80.0)
    speed_limit: float = 13.89
    turn_speed: float = 7.0
    traffic_headway: tuple[float, float] = (3.5, 11.0)
    traffic_speed: tuple[float, float] = (10.0, 13.5)


class GiveWayEnv(DrivingEnv):
    ability = "GiveWay"

    def build_world(self, rng: np.random.Generator) -> World:
        cfg: GiveWayConfig = self.env_config.scenario
        unknown = set(cfg.manoeuvres) - {STRAIGHT, RIGHT, LEFT}
        if unknown:
            raise ValueError(f"GiveWay manoeuvres must be among straight, right, left; got {sorted(unknown)}")
        manoeuvre = str(rng.choice(cfg.manoeuvres))
        approach = float(rng.uniform(*cfg.approach_length))
        limit, half, far = cfg.speed_limit, LANE_WIDTH / 2.0, 150.0
        rb = RoadBuilder(rng)
        east = rb.path([StraightLane([-far, -half], [far, -half], width=LANE_WIDTH, speed_limit=limit)], [rb.add("w", "e", StraightLane([-far, -half], [far, -half], width=LANE_WIDTH, speed_limit=limit))], lines=(DASHED, SOLID), speed_limits=[(0.0, limit)])
        west_lane = StraightLane([far, half], [-far, half], width=LANE_WIDTH, speed_limit=limit)
        west = rb.path([west_lane], [rb.add("e", "w", west_lane)], lines=(NONE, SOLID), speed_limits=[(0.0, limit)])
        # minor road: the ego's approach (northbound) and the other direction, for the BEV
        y0 = -_BOX - approach
        approach_lane = StraightLane([half, y0], [half, -_BOX], width=LANE_WIDTH, line_types=_NONE, speed_limit=limit)
        i_app = rb.add("s", "j", approach_lane)
        rb.path([approach_lane], [i_app], lines=(DASHED, SOLID))
        for a, b in (([-half, -_BOX], [-half, y0]), ([-half, far], [-half, _BOX]), ([half, _BOX], [half, far])):
            lane = StraightLane(a, b, width=LANE_WIDTH, line_types=_NONE, speed_limit=limit)
            rb.path([lane], [rb.add("x", "y", lane)], lines=(DASHED, SOLID) if b[1] > a[1] else (DASHED, SOLID))
        if manoeuvre == STRAIGHT:
            through = StraightLane([half, -_BOX], [half, _BOX], width=LANE_WIDTH, line_types=_NONE, speed_limit=limit)
            exit_pts = np.stack([np.full(60, half), np.linspace(_BOX + 1.0, _BOX + 60.0, 60)], axis=1)
        elif manoeuvre == RIGHT:
            r = _BOX - half
            through = CircularLane([_BOX, -_BOX], r, np.pi, np.pi / 2.0, clockwise=False, width=LANE_WIDTH, line_types=_NONE, speed_limit=cfg.turn_speed)
            exit_pts = east.position(far + _BOX + np.arange(1.0, 61.0))
        else:
            r = _BOX + half
            through = CircularLane([-_BOX, -_BOX], r, 0.0, np.pi / 2.0, clockwise=True, width=LANE_WIDTH, line_types=_NONE, speed_limit=cfg.turn_speed)
            exit_pts = west.position(far + _BOX + np.arange(1.0, 61.0))
        i_thr = rb.add("j", "k", through)
        turn = rb.path([approach_lane, through], [i_app, i_thr], surface=False)
        s_line = approach - 1.0
        s_turn_end = turn.length
        turn_speed = limit if manoeuvre == STRAIGHT else cfg.turn_speed
        route = Path(
            np.concatenate([turn.points, exit_pts]),
            speed_limits=[(0.0, limit), (s_line - 2.0, turn_speed), (s_turn_end + 5.0, limit)],
        )
        rb.surfaces.append(Path(turn.points[turn.s >= approach - 0.5], lines=(NONE, NONE)))
        road = rb.road()
        v0 = float(rng.uniform(0.6, 0.9)) * limit
        ego = EgoVehicle(road, route.position(5.0), float(route.heading(5.0)), v0)
        road.vehicles.append(ego)
        flows = [Flow(p, cfg.traffic_headway, cfg.traffic_speed, priority=True) for p in (east, west)]
        conflicts = tuple(c for c in (find_conflict(route, p) for p in (east, west)) if c is not None)
        zone_end = max(c.s_out for c in conflicts) + 10.0
        give_way = GiveWay(s_line=s_line, conflicts=conflicts, zone=(s_line - 3.0, zone_end))
        world = World(
            road, ego, route, rb.surfaces, [EgoPath(route)], rng,
            dt=1.0 / self.env_config.simulation_frequency, give_ways=[give_way], flows=flows,
            time_limit=route.length / 3.0 + 90.0, cruise_speed=limit,
        )
        for flow in flows:
            world.populate_flow(flow)
        return world
