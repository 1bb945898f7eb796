"""GiveWay: the ego on the minor road of a junction, or at a roundabout entry, must yield.

A crossroads: the major road carries two-way priority traffic; the ego approaches on the
minor road to a give-way line and goes straight on, turns right (joining the near lane) or
turns left (crossing it and joining the far one). A roundabout: the ego enters from the south
arm, yielding to the circulating traffic, and leaves by the east, north or west arm. Entering a conflict while a priority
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
from highway_env.road.lane import CircularLane, LineType, PolyLaneFixedWidth, StraightLane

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
        roundabout_probability: share of routes at a roundabout entry (else a crossroads).
        manoeuvres: the ego's choices at the crossroads, drawn uniformly.
        approach_length: metres of minor road before the give-way line.
        speed_limit: m/s on both roads.
        turn_speed: m/s through the junction.
        traffic_headway: time gaps (s) of the priority traffic, per direction.
        traffic_speed: its speeds (m/s).
    """

    roundabout_probability: float = 0.3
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
        if rng.random() < cfg.roundabout_probability:
            return self._roundabout(cfg, rng)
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

    def _roundabout(self, cfg: GiveWayConfig, rng: np.random.Generator) -> World:
        """Roundabout of radius 18 m, counter-clockwise; the ego enters from the south arm."""
        radius, half, arm = 18.0, LANE_WIDTH / 2.0, 100.0
        limit, ring_speed = cfg.speed_limit, cfg.turn_speed + 1.0
        rb = RoadBuilder(rng)
        ring = CircularLane([0.0, 0.0], radius, 0.0, 2.0 * np.pi, clockwise=True, width=LANE_WIDTH, line_types=_NONE, speed_limit=ring_speed)
        rb.path([ring], [rb.add("ring", "ring", ring)], lines=(SOLID, SOLID))

        def ring_point(phase: float):
            return radius * np.array([np.cos(phase), np.sin(phase)]), phase + np.pi / 2.0

        def connector(a, ha, b, hb) -> PolyLaneFixedWidth:
            d = np.linalg.norm(np.asarray(b) - np.asarray(a)) / 3.0
            c1 = np.asarray(a) + d * np.array([np.cos(ha), np.sin(ha)])
            c2 = np.asarray(b) - d * np.array([np.cos(hb), np.sin(hb)])
            t = np.linspace(0.0, 1.0, 24)[:, None]
            pts = (1 - t) ** 3 * a + 3 * (1 - t) ** 2 * t * c1 + 3 * (1 - t) * t**2 * c2 + t**3 * b
            return PolyLaneFixedWidth([tuple(p) for p in pts], width=LANE_WIDTH, line_types=_NONE, speed_limit=ring_speed)

        # arms: (direction of the arm from the centre, inbound lane, outbound lane)
        arms = {}
        for name, angle in (("south", -np.pi / 2.0), ("east", 0.0), ("north", np.pi / 2.0), ("west", np.pi)):
            out_dir = np.array([np.cos(angle), np.sin(angle)])
            right = np.array([out_dir[1], -out_dir[0]])
            start = out_dir * (radius + 12.0)
            outbound = StraightLane(start + right * half, start + right * half + out_dir * arm, width=LANE_WIDTH, line_types=_NONE, speed_limit=limit)
            inbound = StraightLane(start - right * half + out_dir * arm, start - right * half, width=LANE_WIDTH, line_types=_NONE, speed_limit=limit)
            arms[name] = (angle, rb.add(name, "o", outbound), outbound, rb.add(name, "i", inbound), inbound)
            rb.path([outbound], [arms[name][1]], lines=(DASHED, SOLID))
            rb.path([inbound], [arms[name][3]], lines=(NONE, SOLID))

        def entry(name):
            angle, _, _, i_in, inbound = arms[name]
            p, h = ring_point(angle + 0.55)
            lane = connector(inbound.position(inbound.length, 0.0), angle + np.pi, p, h)
            return lane, rb.add(name, "ring_in", lane), angle + 0.55

        def exit_(name):
            angle, i_out, outbound, _, _ = arms[name]
            p, h = ring_point(angle - 0.55)
            lane = connector(p, h, outbound.position(0.0, 0.0), angle)
            return lane, rb.add("ring_out", name, lane), angle - 0.55

        def ring_arc(phase_from: float, phase_to: float):
            phase_to = phase_to if phase_to > phase_from else phase_to + 2.0 * np.pi
            arc = CircularLane([0.0, 0.0], radius, phase_from, phase_to, clockwise=True, width=LANE_WIDTH, line_types=_NONE, speed_limit=ring_speed)
            return arc, rb.add("arc", "arc", arc)

        # priority traffic: in from the west arm, round past the south entry, out to the north
        w_in, i_w_in, ph_w = entry("west")
        n_out, i_n_out, ph_n = exit_("north")
        arc, i_arc = ring_arc(ph_w, ph_n)
        west_in, north_out = arms["west"][4], arms["north"][2]
        npc_path = rb.path([west_in, w_in, arc, n_out, north_out], [arms["west"][3], i_w_in, i_arc, i_n_out, arms["north"][1]], surface=False, speed_limits=[(0.0, limit)])
        npc_path.speed_limits = [(0.0, limit), (west_in.length - 5.0, ring_speed), (west_in.length + w_in.length + arc.length + n_out.length, limit)]
        npc_path.__post_init__()
        # the ego: in from the south arm to the east, north or west exit
        leave = str(rng.choice(["east", "north", "west"]))
        s_in, i_s_in, ph_s = entry("south")
        out, i_out, ph_out = exit_(leave)
        e_arc, i_e_arc = ring_arc(ph_s, ph_out)
        south_in = arms["south"][4]
        exit_lane = arms[leave][2]
        route = rb.path([south_in, s_in, e_arc, out, exit_lane], [arms["south"][3], i_s_in, i_e_arc, i_out, arms[leave][1]], surface=False)
        s_line = south_in.length - 1.0
        s_ring_end = south_in.length + s_in.length + e_arc.length + out.length
        route.speed_limits = [(0.0, limit), (s_line - 2.0, ring_speed), (s_ring_end + 5.0, limit)]
        route.__post_init__()
        for lane in (w_in, n_out, s_in, out):
            rb.surfaces.append(Path.from_lanes([lane], lines=(NONE, NONE)))
        road = rb.road()
        v0 = float(rng.uniform(0.6, 0.9)) * limit
        ego = EgoVehicle(road, route.position(5.0), float(route.heading(5.0)), v0)
        road.vehicles.append(ego)
        flow = Flow(npc_path, cfg.traffic_headway, (ring_speed - 1.5, ring_speed + 1.0), priority=True)
        conflict = find_conflict(route, npc_path)
        give_way = GiveWay(s_line=s_line, conflicts=(conflict,), zone=(s_line - 3.0, conflict.s_out + 10.0))
        world = World(
            road, ego, route, rb.surfaces, [EgoPath(route)], rng,
            dt=1.0 / self.env_config.simulation_frequency, give_ways=[give_way], flows=[flow],
            time_limit=route.length / 3.0 + 90.0, cruise_speed=limit,
        )
        world.populate_flow(flow)
        return world
