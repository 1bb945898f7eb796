"""The privileged expert: a stateless planner over the simulator state.

:meth:`ExpertPlanner.plan` reads a :class:`~dell_rl.world.world.World` at any moment —
including states a learner drove into — and returns 10 future waypoints in the ego frame at
:data:`~dell_rl.data.keys.WAYPOINT_SPACING` metres apart along the path it plans, a target speed, and the action the
shared :class:`~dell_rl.control.WaypointController` takes to follow that plan.

How it plans:

* **Lane choice** (MOBIL-style): among the ego's lanes (:class:`~dell_rl.world.world.EgoPath`)
  it keeps the lane it is in unless another lane is better by a threshold and safe — the new
  follower need not brake harder than ``safe_decel``, there is room beside and ahead. Lanes
  that end (on-ramps) must be left; the oncoming lane is used only to pass a slow or stopped
  vehicle, only when the whole pass fits before the oncoming traffic arrives (time-to-arrival
  against the pass time, with margin), and a pass that stops fitting is aborted while the ego
  can still fall back behind the vehicle it is passing.
* **Speed** (IDM along the chosen lane): leaders predicted at constant speed; virtual stopped
  leaders at red or yellow lights (unless too close to stop), at unserved stop signs, at the end
  of an on-ramp, and at give-way lines while a priority vehicle's predicted occupancy of a
  conflict overlaps the ego's, with margins; speed limits anticipated with comfortable
  braking.
* **Waypoints**: the path along the chosen lane, a point every ``WAYPOINT_SPACING`` metres,
  with the lateral offset decaying exponentially to the lane centre over ``lane_change_tau``
  seconds of driving at the current speed (at least ``min_lane_change_length`` metres; memoryless,
  so re-planning from any state is consistent). How fast to drive it is the target speed's job.
* **Perception**: with ``perception=(radius, count)`` the planner sees only the agents the
  observation lists (:meth:`World.nearest_agents`, the ``obs/objects`` rule), so a learner can
  tell from its input everything the expert reacted to; the env sets it from its
  :class:`~dell_rl.data.keys.ObservationSpec`. Lights, stop signs, lanes and speed limits
  stay known, as the observation shows them too.

Example:
    >>> import gymnasium as gym
    >>> import dell_rl
    >>> env = gym.make("dell/Merge-v0")
    >>> obs, info = env.reset(seed=0)
    >>> plan = env.unwrapped.expert.plan(env.unwrapped.world)
    >>> plan.waypoints.shape, plan.action.shape
    ((10, 2), (2,))
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from dell_rl.control import ACCELERATION_RANGE, WaypointController
from dell_rl.data.keys import NUM_WAYPOINTS, WAYPOINT_SPACING
from dell_rl.world.agents import IDM, idm_acceleration, idm_travel_times
from dell_rl.world.regulations import STOP_SIGN, STOP_ZONE, YELLOW
from dell_rl.world.world import LANE_CAPTURE, EgoPath, World

ARC = WAYPOINT_SPACING * np.arange(1, NUM_WAYPOINTS + 1)

# A pass via the oncoming lane (ExpertPlanner._pass_fits):
#: braking (m/s²) with which the ego could still drop back behind the vehicle it is passing
PASS_ABORT_DECEL = 5.0
#: m/s the ego passes faster than the vehicle it passes, at least
PASS_SPEED_MARGIN = 5.0
#: m left between the ego and an oncoming vehicle / a standing obstacle when the pass ends
ONCOMING_CLEARANCE = 5.0
STANDING_CLEARANCE = 10.0


@dataclass
class ExpertPlan:
    """The expert's output for one state."""

    waypoints: np.ndarray  # [10, 2] float32, ego frame
    target_speed: float  # m/s: speed + acceleration / speed_gain, so the controller reproduces the action
    action: np.ndarray  # [2] float32: acceleration, steering
    lane: int  # index of the chosen ego path


class _Neighbour(NamedTuple):
    """The nearest agent ahead of (or behind) the ego in a lane."""

    gap: float  # m between the two bumpers
    speed: float  # m/s along the lane
    index: int  # into ``world.agents``


@dataclass
class _Lane:
    """One ego path seen from the ego: coordinates of everyone projected onto it."""

    index: int
    spec: EgoPath
    s_ego: float
    lat_ego: float
    s: np.ndarray  # agents' arc length on this path
    lat: np.ndarray
    along: np.ndarray  # agents' speed along the path direction
    length: np.ndarray
    v_ego: float
    ego_length: float

    def contact_distance(self) -> np.ndarray:
        """Half the sum of each agent's and the ego's length: the distance between their
        centres at which the two touch, bumper to bumper."""
        return (self.length + self.ego_length) / 2.0

    def ahead(self) -> np.ndarray:
        return (np.abs(self.lat) < LANE_CAPTURE) & (self.s > self.s_ego)

    def leader(self) -> _Neighbour | None:
        """The nearest agent ahead in this lane, or None.

        On an oncoming lane, oncoming vehicles count only when a collision is under 2 s away
        (the pass logic keeps clear of them otherwise).
        """
        mask = self.ahead()
        if self.spec.kind == "opposing":
            gap = self.s - self.s_ego - self.contact_distance()
            closing = np.maximum(self.v_ego - self.along, 1e-3)
            mask &= (self.along > -0.5) | (gap / closing < 2.0)
        if not mask.any():
            return None
        k = int(np.where(mask, self.s, np.inf).argmin())
        return _Neighbour(self.s[k] - self.s_ego - self.contact_distance()[k], self.along[k], k)

    def follower(self) -> _Neighbour | None:
        """The nearest agent behind (or level with) the ego in this lane, or None."""
        mask = (np.abs(self.lat) < LANE_CAPTURE) & (self.s <= self.s_ego)
        if not mask.any():
            return None
        k = int(np.where(mask, self.s, -np.inf).argmax())
        return _Neighbour(self.s_ego - self.s[k] - self.contact_distance()[k], self.along[k], k)


@dataclass
class ExpertPlanner:
    """Stateless privileged planner. See the module docstring for the method.

    Args:
        idm: the expert's own car-following parameters.
        controller: turns the plan into an action (the same controller drives learners).
        lane_change_tau: time constant (s) of the lateral convergence to the chosen lane.
        min_lane_change_length: its distance constant (m) at low speed (``lane_change_tau`` ×
            speed, but not less).
        safe_decel: the braking (m/s²) a lane change may impose on the new follower.
        change_threshold: acceleration advantage (m/s²) a lane must offer to be chosen.
        keep_right_bias: advantage credited to the preferred lane.
        pass_margin: seconds of margin between the end of a pass and the oncoming traffic.
        cross_margin: seconds between the ego's and a priority vehicle's use of a conflict.
        line_setback: metres short of a stop-sign or traffic-light line (beyond
            ``stop_margin``) where the ego stands, inside the 6 m stop zone where a stop counts:
            room for a learner that brakes a little late to still stand before the line (env
            config ``expert: {line_setback: 2.0}``; 0 by default).
        perception: ``(radius m, count)``: plan with only the ``count`` agents nearest to the
            ego within ``radius`` (None: every agent of the world).
    """

    idm: IDM = IDM(a_max=2.0, b_comf=3.0, headway=1.2, min_gap=3.0)
    controller: WaypointController = None
    lane_change_tau: float = 0.9
    min_lane_change_length: float = 2.0  # m over which a lateral offset decays at low speed
    safe_decel: float = 2.0
    change_threshold: float = 0.3
    keep_right_bias: float = 0.2
    pass_margin: float = 2.0
    pass_acceleration: float = 3.0
    cross_margin: float = 1.0
    merge_decel: float = 1.5  # the most a priority vehicle may have to brake behind a joining ego
    occupancy_slack: float = 0.5  # s added to the ego's predicted time to clear a conflict
    junction_speed: float = 8.0
    stop_margin: float = 1.0
    line_setback: float = 0.0
    overlap: float = 2.3  # m of lateral offset below which the ego still blocks a lane
    obstacle_gap: float = 6.0  # m left before a standing obstacle, room to steer around it
    stop_onset: float = 0.8
    ramp_end_onset: float = 1.5
    mandatory_decel: float = 3.0
    emergency_decel: float = 2.0
    priority_decel: float = 2.5  # below the 3 m/s² that counts as not yielding
    perception: tuple[float, int] | None = None

    def __post_init__(self) -> None:
        if self.controller is None:
            self.controller = WaypointController()
        if not 0.0 <= self.line_setback + self.stop_margin < STOP_ZONE:
            raise ValueError(
                f"ExpertPlanner: line_setback + stop_margin ({self.line_setback} + {self.stop_margin} m) must lie "
                f"in [0, {STOP_ZONE}) m, the stop zone before a stop-sign line where a stop counts"
            )
        self._route_stop_cache = None
        self._visible = None  # (world, mask): the agents perceived in the state being planned

    # --- entry point -------------------------------------------------------------------------
    def plan(self, world: World) -> ExpertPlan:
        ego = world.ego
        self._visible = (world, self._perceived(world))
        lanes = self._lanes(world)
        current = min(lanes, key=lambda ln: abs(ln.lat_ego))
        target = self._choose_lane(world, lanes, current)
        acc = self._acceleration(world, target, lanes)
        if target is not current and abs(current.lat_ego) < self.overlap:
            acc = min(acc, self._acceleration(world, current, lanes, leaving=True))
        if target is current and (current.spec.kind == "ramp" or self._blocked(world, current)):
            acc = min(acc, self._gap_seeking(world, lanes, current))
        waypoints = self._waypoints(world, target)
        target_speed = max(0.0, ego.speed + acc / self.controller.speed_gain)
        action = self.controller(waypoints, target_speed, ego.speed)
        return ExpertPlan(
            waypoints=waypoints.astype(np.float32),
            target_speed=float(target_speed),
            action=action,
            lane=target.index,
        )

    # --- geometry ----------------------------------------------------------------------------
    def _seen(self, world: World) -> np.ndarray:
        """The perception mask of the state :meth:`plan` is planning (computed if called alone)."""
        cached = self._visible
        if cached is not None and cached[0] is world and len(cached[1]) == len(world.agents):
            return cached[1]
        return self._perceived(world)

    def _perceived(self, world: World) -> np.ndarray:
        """Mask over ``world.agents`` of the agents the planner may react to."""
        if self.perception is None:
            return np.ones(len(world.agents), dtype=bool)
        mask = np.zeros(len(world.agents), dtype=bool)
        mask[world.nearest_agents(*self.perception)] = True
        return mask

    def _lanes(self, world: World) -> list[_Lane]:
        pos = world.positions()
        head = world.headings()
        speed = world.speeds()
        length = world.lengths()
        out = []
        for i, spec in enumerate(world.ego_paths):
            s, lat = spec.path.project(pos)
            lat = np.where(np.concatenate([[True], self._seen(world)]), lat, np.inf)  # unseen: in no lane
            along = speed * np.cos(head - spec.path.heading(s))
            out.append(_Lane(i, spec, float(s[0]), float(lat[0]), s[1:], lat[1:], along[1:], length[1:],
                             v_ego=float(along[0]), ego_length=float(length[0])))
        return out

    # --- speed -------------------------------------------------------------------------------
    def _desired_speed(self, world: World) -> float:
        route, s = world.route, world.route_s
        front = s + world.ego.LENGTH / 2.0
        limit = float(route.speed_limit(front))
        v_next, d_next = route.next_speed_limit(front)
        allowed = np.sqrt(v_next**2 + 2.0 * 2.0 * max(0.0, d_next - 2.0))
        return float(min(world.cruise_speed, limit, allowed))

    def _stops(self, world: World, lane: _Lane) -> list[tuple[float, float]]:
        """Virtual stopped obstacles on ``lane``: (arc length the ego's front must stay behind,
        stopping-law onset). The end of an on-ramp is braked for late: merging should happen
        well before it."""
        to_lane = lane.s_ego - world.route_s  # route s → lane s (parallel lanes)
        stops = [(s + to_lane, onset) for s, onset in self._route_stops(world)]
        if lane.spec.end_s is not None:
            stops.append((lane.spec.end_s, self.ramp_end_onset))
        return stops

    def _route_stops(self, world: World) -> list[tuple[float, float]]:
        """Stops on the route from lights, stop signs and give-way lines (route arc length).

        The same for every lane, so computed once per state (a cache holding the world it was
        computed for and its time, so the planner stays a pure function of the world).
        """
        key = (world.time, world.route_s, world.ego.speed)
        cache = self._route_stop_cache
        if cache is not None and cache[0] is world and cache[1] == key:
            return cache[2]
        ego = world.ego
        front_route = world.route_s + ego.LENGTH / 2.0
        stops = []
        for line in world.stop_lines:
            if line.path is not world.route or line.s < front_route - 0.5:
                continue
            if not line.active(world.time, world.served(line)):
                continue
            gap = line.s - front_route
            if line.kind != STOP_SIGN and line.state(world.time) == YELLOW and ego.speed**2 / (2 * 4.0) > gap - 0.5:
                continue  # too close to stop for a yellow: go through
            stops.append((line.s - self.line_setback, self.stop_onset))
        for gw in world.give_ways:
            if front_route < gw.s_line + 0.5:
                if not self._clear_to_go(world, gw):
                    stops.append((gw.s_line, self.stop_onset))
                continue
            # past the line: if the conflicts ahead stopped being free, wait before the next one
            # when there is still room to stop comfortably
            ahead = sorted((c for c in gw.conflicts if c.s_in - 0.5 > front_route), key=lambda c: c.s_in)
            behind = [c.s_out for c in gw.conflicts if c.s_in < (ahead[0].s_in if ahead else -np.inf)]
            # a place to wait only if the whole ego would stand clear of the conflicts before it
            can_wait = bool(ahead) and ahead[0].s_in - 0.5 - ego.LENGTH > max(behind, default=-np.inf) + 0.5
            if can_wait and not self._clear_to_go(world, gw, ahead):
                room = ahead[0].s_in - 0.5 - front_route
                if ego.speed**2 / (2.0 * room) < self.idm.b_comf + 1.0:
                    stops.append((ahead[0].s_in - 0.5, 0.0))
        self._route_stop_cache = (world, key, stops)
        return stops

    def _acceleration(self, world: World, lane: _Lane, lanes: list[_Lane], leaving: bool = False) -> float:
        """IDM acceleration along ``lane``; ``leaving``: the ego is changing out of it, so it
        may creep closer to a standing obstacle in it. On the oncoming lane the ego
        accelerates at ``pass_acceleration`` to keep the pass short."""
        v = world.ego.speed
        desired = self._desired_speed(world)
        acc = idm_acceleration(self.idm, v, desired)
        if lane.spec.kind == "opposing":
            acc = idm_acceleration(IDM(a_max=self.pass_acceleration, b_comf=self.idm.b_comf), v, desired)
        leader = lane.leader()
        if leader is not None:
            gap, v_lead, k = leader
            if world.agents[k].static:
                acc = min(acc, self._stop_at(v, gap - (0.0 if leaving else self.obstacle_gap)))
            else:
                acc = min(acc, idm_acceleration(self.idm, v, desired, gap, v_lead))
        for s_stop, onset in self._stops(world, lane):
            acc = min(acc, self._stop_at(v, s_stop - lane.s_ego - world.ego.LENGTH / 2.0, onset))
        return float(min(max(acc, ACCELERATION_RANGE[0]), ACCELERATION_RANGE[1]))

    def _stop_at(self, v: float, gap: float, onset: float | None = None) -> float:
        """Stopping law for a standing target ``gap`` metres ahead (front bumper to stop point).

        Constant deceleration ``v²/2g`` once it reaches ``stop_onset·b_comf``, free before:
        the ego keeps its speed (to find a gap beside) until it has to brake, then stops with a
        constant, comfortable deceleration; re-planning from any state stays on that profile.
        """
        g = gap - self.stop_margin
        if g <= 0.0:
            return -max(4.0, 2.0 * v)
        need = v * v / (2.0 * g)
        # ``<=``: a standing ego always creeps towards a stop point with room before it, also
        # with onset 0 (the wait before a conflict past the give-way line), where ``<`` held it
        # still wherever it stood, 8 m short of the wait point and, from there, never clear
        if need <= (self.stop_onset if onset is None else onset) * self.idm.b_comf:
            return np.inf
        return -need

    # --- lane choice -------------------------------------------------------------------------
    def _choose_lane(self, world: World, lanes: list[_Lane], current: _Lane) -> _Lane:
        if current.spec.kind == "opposing":
            return self._while_passing(world, lanes, current)
        midway = self._continuing(world, lanes, current)
        if midway is not None:
            return midway
        leader = current.leader()
        if leader is not None and world.agents[leader.index].acceleration < -self.emergency_decel:
            return current  # brake in lane behind a hard-braking leader; do not swerve
        best, best_gain = current, self.change_threshold
        acc_current = self._acceleration(world, current, lanes)
        for lane in lanes:
            if lane is current or lane.spec.kind == "ramp" or not self._reachable(current, lane):
                continue
            if lane.spec.kind == "opposing":
                if not self._overtake_wanted(world, current) or not self._pass_fits(world, lane, current):
                    continue
                gain = 10.0
            else:
                if not self._change_safe(world, lane, current):
                    continue
                gain = self._acceleration(world, lane, lanes) - acc_current
                gain += self.keep_right_bias * (float(lane.spec.preferred) - float(current.spec.preferred))
                if current.spec.kind == "ramp":
                    gain += 5.0
            if gain > best_gain:
                best, best_gain = lane, gain
        return best

    def _continuing(self, world: World, lanes: list[_Lane], current: _Lane) -> _Lane | None:
        """Mid-way through a lane change: the lane the ego is moving towards, if still safe."""
        if abs(current.lat_ego) < 0.8:
            return None
        ego = world.ego
        v_lat = ego.speed * np.sin(ego.heading - float(current.spec.path.heading(current.s_ego)))
        if abs(v_lat) < 0.05:
            return None
        for lane in lanes:
            if lane is current or lane.spec.kind in ("ramp", "opposing") or not self._reachable(current, lane):
                continue
            toward = np.sign(current.lat_ego - lane.lat_ego) == np.sign(v_lat)
            if toward and self._change_safe(world, lane, current):
                return lane
        return None

    def _while_passing(self, world: World, lanes: list[_Lane], current: _Lane) -> _Lane:
        """On the oncoming lane: return when past and safe; abort while the ego can fall back."""
        own = self._own_lane(lanes)
        if own is None:
            return current
        if self._change_safe(world, own, current) and self._passed(own):
            return own
        if not self._pass_fits(world, current, own, started=True):
            return own
        return current

    @staticmethod
    def _passed(own: _Lane) -> bool:
        """Nothing in the own lane overlaps the ego or is just ahead of it."""
        near = (np.abs(own.lat) < LANE_CAPTURE) & (own.s > own.s_ego - own.contact_distance() - 1.0) & (own.s < own.s_ego + 25.0)
        return not near.any()

    @staticmethod
    def _reachable(current: _Lane, lane: _Lane) -> bool:
        return abs(lane.lat_ego) < 1.5 * lane.spec.path.width + 0.5 and -5.0 < lane.s_ego < lane.spec.path.length

    @staticmethod
    def _own_lane(lanes: list[_Lane]) -> _Lane | None:
        own = [ln for ln in lanes if ln.spec.kind == "lane"]
        return min(own, key=lambda ln: abs(ln.lat_ego)) if own else None

    def _change_safe(self, world: World, lane: _Lane, current: _Lane) -> bool:
        """MOBIL's safety criterion, with room beside; relaxed once the change is under way."""
        v = world.ego.speed
        committed = abs(lane.lat_ego) < LANE_CAPTURE + 0.2
        beside = (np.abs(lane.lat) < LANE_CAPTURE) & (np.abs(lane.s - lane.s_ego) < lane.contact_distance() + 1.0)
        if beside.any():
            return False
        safe = 6.0 if committed else self.mandatory_decel if self._blocked(world, current) else self.safe_decel
        follower = lane.follower()
        if follower is not None:
            gap, v_f, k = follower
            # the follower must be able to slow to the ego's speed braking at most `safe`
            need = max(0.0, v_f - v) ** 2 / (2.0 * safe) + 0.5 * max(v_f, 0.0) + 2.0
            if gap < need:
                return False
            agent = world.agents[k]
            if agent.priority and not committed:  # it must not have to brake hard for the ego
                a_f = idm_acceleration(agent.idm, max(v_f, 0.0), max(agent.desired_speed, 1.0), gap, v)
                if a_f < -self.priority_decel:
                    return False
        leader = lane.leader()
        if leader is not None:
            gap, v_l, _ = leader
            if gap < 2.0 or idm_acceleration(self.idm, v, self._desired_speed(world), gap, v_l) < -self.safe_decel - 1.0:
                return False
        return True

    def _gap_seeking(self, world: World, lanes: list[_Lane], current: _Lane) -> float:
        """Acceleration that lines the ego up with a usable gap of a neighbouring lane.

        Used while the ego must leave its lane (blocked, or an ending ramp) and cannot yet. The
        gaps between consecutive vehicles of each neighbouring lane that are long enough are
        candidates; the one the ego can line up with soonest (faster than its traffic to reach a
        gap ahead, slower for one behind), before its own lane ends, is chosen, and the ego
        follows that gap's front vehicle (braking at most ``b_comf`` to fall back).
        """
        v = world.ego.speed
        desired = self._desired_speed(world)
        room = current.spec.end_s - current.s_ego if current.spec.end_s is not None else np.inf
        best_t, best_acc = np.inf, None
        for lane in lanes:
            if lane is current or lane.spec.kind != "lane" or not self._reachable(current, lane):
                continue
            on = np.nonzero((np.abs(lane.lat) < LANE_CAPTURE) & (np.abs(lane.s - lane.s_ego) < 150.0))[0]
            order = on[np.argsort(lane.s[on])]
            # gaps: (rear index or None, front index or None)
            bounds = [None, *order.tolist(), None]
            for rear, front in zip(bounds[:-1], bounds[1:], strict=True):
                s_rear = lane.s[rear] + lane.length[rear] / 2.0 if rear is not None else -np.inf
                s_front = lane.s[front] - lane.length[front] / 2.0 if front is not None else np.inf
                speeds = [lane.along[i] for i in (rear, front) if i is not None]
                v_gap = float(np.mean(speeds)) if speeds else desired
                need = lane.ego_length + 2.0 * (self.idm.min_gap + self.idm.headway * v_gap)
                if s_front - s_rear < need:
                    continue
                # a spot just far enough behind the front car and ahead of the rear car
                spot = min(max(lane.s_ego, s_rear + need / 2.0), s_front - need / 2.0)
                d = spot - lane.s_ego
                rel = desired - v_gap if d > 0 else 5.0
                if rel < 0.5:
                    continue
                t = abs(d) / rel
                if v_gap * t > room - 10.0:
                    continue
                if t < best_t:
                    # close in on the spot at up to 8 m/s relative, then ride at the gap's speed
                    v_star = min(desired, v_gap + float(min(max(0.5 * d, -5.0), 8.0)))
                    acc = float(min(max(v_star - v, -self.idm.b_comf), self.idm.a_max))
                    best_t, best_acc = t, acc
        return np.inf if best_acc is None else best_acc

    @staticmethod
    def _blocked(world: World, lane: _Lane) -> bool:
        """A standing vehicle or obstacle ahead in ``lane`` within 120 m."""
        leader = lane.leader()
        return leader is not None and leader.gap < 120.0 and world.agents[leader.index].static

    def _overtake_wanted(self, world: World, current: _Lane) -> bool:
        leader = current.leader()
        if leader is None:
            return False
        gap, v_lead, _ = leader
        return gap < 40.0 and v_lead < 0.5 * self._desired_speed(world)

    def _pass_fits(self, world: World, opposing: _Lane, own: _Lane, started: bool = False) -> bool:
        """Whether passing the own-lane leader via the oncoming lane ends before oncoming traffic."""
        v = world.ego.speed
        leader = own.leader()
        if leader is None:
            return True
        gap, v_slow, k = leader
        if started and gap < max(0.0, v - v_slow) ** 2 / (2.0 * PASS_ABORT_DECEL) + 3.0:
            return True  # too close to fall back behind it any more: committed, complete the pass
        v_pass = max(self._desired_speed(world), v_slow + PASS_SPEED_MARGIN)
        rel_needed = gap + world.agents[k].LENGTH + own.ego_length + 12.0  # get fully past, with room to return
        t, travelled, rel, vel = 0.0, 0.0, 0.0, v
        while rel < rel_needed and t < 30.0:
            vel = min(v_pass, vel + self.pass_acceleration * 0.1)
            travelled += vel * 0.1
            rel += (vel - v_slow) * 0.1
            t += 0.1
        # oncoming agents: moving against the ego's direction in the oncoming lane, ahead of it or
        # not yet past it
        on = ((np.abs(opposing.lat) < LANE_CAPTURE) & (opposing.s > opposing.s_ego - opposing.contact_distance())
              & (opposing.along < 0.5))
        static = on & (np.abs(opposing.along) < 0.5)
        for j in np.nonzero(on)[0]:
            dist = opposing.s[j] - opposing.s_ego - opposing.contact_distance()[j]
            if static[j]:
                if dist < travelled + STANDING_CLEARANCE:
                    return False
                continue
            closing = -opposing.along[j]
            if dist - closing * (t + self.pass_margin) < travelled + ONCOMING_CLEARANCE:
                return False
        return True

    # --- give way ----------------------------------------------------------------------------
    def _clear_to_go(self, world: World, gw, conflicts=None) -> bool:
        """Whether every conflict of a give-way line is free for the ego's whole passage.

        The ego's times to enter and leave each conflict come from rolling out its own free-road
        IDM from the current speed; priority vehicles are predicted at constant speed. A
        crossing needs ``cross_margin`` seconds between the two occupancies; a merge needs the
        priority vehicle, arriving behind the ego, to brake at most ``safe_decel`` for it.
        """
        ego = world.ego
        v_go = min(self.junction_speed, self._desired_speed(world) + 1e-3)
        s_front = world.route_s + ego.LENGTH / 2.0
        for c in gw.conflicts if conflicts is None else conflicts:
            t_in, t_out = idm_travel_times(self.idm, ego.speed, v_go, (c.s_in - s_front, c.s_out + ego.LENGTH - s_front))
            t_out += self.occupancy_slack
            for agent, seen in zip(world.agents, self._seen(world), strict=True):
                if not seen or agent.path is not c.path or agent.static:
                    continue
                front, rear = agent.s + agent.LENGTH / 2.0, agent.s - agent.LENGTH / 2.0
                if rear > c.p_out:
                    continue  # already through
                v = max(agent.speed, 1.0)
                a_in = max(0.0, (c.p_in - front) / v)
                a_out = (c.p_out - rear) / v
                if c.kind == "cross":
                    if a_in < t_out + self.cross_margin and a_out > t_in - self.cross_margin:
                        return False
                    continue
                if a_out < t_in - 0.5:
                    continue  # it passes before the ego joins: the ego follows it
                # the ego joins ahead of it: can it keep following without braking hard?
                gap_then = c.p_out - ego.LENGTH / 2.0 - (front + agent.speed * t_out)
                if gap_then < 2.0:
                    return False
                a_f = idm_acceleration(agent.idm, agent.speed, max(agent.desired_speed, 1.0), gap_then, v_go)
                if a_f < -self.merge_decel:
                    return False
        return True

    # --- waypoints ---------------------------------------------------------------------------
    def _waypoints(self, world: World, target: _Lane) -> np.ndarray:
        """The path along ``target``: a point every ``WAYPOINT_SPACING`` m of arc length, the
        lateral offset decaying over ``lane_change_tau`` s at the current speed (at least over
        ``min_lane_change_length`` m), in the ego frame."""
        ego = world.ego
        length = max(ego.speed * self.lane_change_tau, self.min_lane_change_length)
        lat = target.lat_ego * np.exp(-ARC / length)
        world_pts = target.spec.path.position(target.s_ego + ARC, lat)
        d = world_pts - ego.position
        c, sn = np.cos(ego.heading), np.sin(ego.heading)
        return np.stack([c * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + c * d[:, 1]], axis=1)
