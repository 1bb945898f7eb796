"""The simulated world of one episode: highway-env road and vehicles, our traffic and rules.

:class:`World` owns everything a scenario builds: the highway-env :class:`Road` (lane network
and vehicle list, so highway-env's own observations and rendering still work on it), the
:class:`~dell_rl.world.path.Path` geometry of lanes and routes, the NPC :class:`Agent` s and
traffic flows, stop lines, traffic lights and give-way conflicts. :meth:`World.step` advances
it by one simulation frame with numpy-vectorised leader search and ego-centred collision
checks, and records the events the scoring needs (collisions, forced braking of priority
traffic, stop-sign service).

The privileged expert reads a :class:`World`; it never changes it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from highway_env.road.road import Road
from highway_env.vehicle.kinematics import Vehicle

from dell_rl.control import ACCELERATION_RANGE, STEERING_RANGE
from dell_rl.world.agents import DEFAULT_IDM, IDM, VEHICLE, Agent, idm_acceleration
from dell_rl.world.path import Path
from dell_rl.world.regulations import STOP_SIGN, STOP_SPEED, STOP_ZONE, GiveWay, StopLine

#: an NPC reacts to anything whose centre is this close (m) to its lane centre
LANE_CAPTURE = 2.8
#: an NPC reacts to a vehicle driving against its lane only this close (m) to its lane centre
ONCOMING_CAPTURE = 1.8
#: an NPC brakes for something crossing its lane unless it clears this many seconds before
#: the NPC arrives
CROSSING_SLACK = 0.5
#: a priority vehicle braking harder than this (m/s²) because of the ego was not yielded to
FORCED_BRAKE = 3.0


class EgoVehicle(Vehicle):
    """The controlled vehicle: highway-env's bicycle model, no reversing, clipped inputs."""

    MIN_SPEED = 0.0
    MAX_SPEED = 40.0

    # highway-env's ``on_state_update`` searches every lane of the network for the closest one
    # after each frame; nothing of ours reads the ego's lane, so the search runs when
    # ``lane_index`` or ``lane`` is read, on the pose of the last update (README, "Benchmarks").
    _lane_pose: tuple[np.ndarray, float] | None = None

    def on_state_update(self) -> None:
        if self.road:
            self._lane_pose = (self.position.copy(), self.heading)
            if self.road.record_history:
                self.history.appendleft(self.create_from(self))

    def _update_lane(self) -> None:
        position, heading = self._lane_pose
        self._lane_pose = None
        self.__dict__["lane_index"] = self.road.network.get_closest_lane_index(position, heading)
        self.__dict__["lane"] = self.road.network.get_lane(self.__dict__["lane_index"])

    def _lane_attribute(name: str) -> property:  # a class-body helper, deleted below
        """``lane_index`` / ``lane``: a pending search is run first, on read and on write (so a
        value set by hand holds until the next update, as with the eager search)."""

        def get(self):
            if self._lane_pose is not None:
                self._update_lane()
            return self.__dict__[name]

        def set_(self, value) -> None:
            if self._lane_pose is not None:
                self._update_lane()
            self.__dict__[name] = value

        return property(get, set_)

    lane_index = _lane_attribute("lane_index")
    lane = _lane_attribute("lane")
    del _lane_attribute

    def step(self, dt: float) -> None:
        self.action["acceleration"] = float(min(max(self.action["acceleration"], ACCELERATION_RANGE[0]), ACCELERATION_RANGE[1]))
        self.action["steering"] = float(min(max(self.action["steering"], STEERING_RANGE[0]), STEERING_RANGE[1]))
        if self.speed + self.action["acceleration"] * dt < 0.0:
            self.action["acceleration"] = -self.speed / dt
        super().step(dt)
        self.speed = float(min(max(self.speed, 0.0), self.MAX_SPEED))


@dataclass
class EgoPath:
    """A lane the ego may drive along.

    ``kind``: ``"lane"`` (a lane of the route's road), ``"opposing"`` (the oncoming lane,
    usable to overtake), ``"ramp"`` (a lane that ends at ``end_s``: the ego must leave it).
    """

    path: Path
    kind: str = "lane"
    end_s: float | None = None
    preferred: bool = False  # the lane to keep to when nothing else matters (keep right)


@dataclass
class Flow:
    """A stream of NPCs entering ``path`` at ``s = 0`` with random gaps (s) and speeds."""

    path: Path
    headway: tuple[float, float]  # seconds between entries
    speed: tuple[float, float]  # m/s
    priority: bool = False
    obeys_stops: bool = False
    next_entry: float = 0.0  # time of the next entry


@dataclass
class WorldEvents:
    """What happened during the last frame."""

    collisions: list[Agent] = field(default_factory=list)
    forced_brakes: list[Agent] = field(default_factory=list)
    crossed_stop_lines: list[StopLine] = field(default_factory=list)


class World:
    """One episode's world. Scenarios build it; envs step it; the expert reads it."""

    def __init__(
        self,
        road: Road,
        ego: EgoVehicle,
        route: Path,
        lanes: list[Path],
        ego_paths: list[EgoPath],
        rng: np.random.Generator,
        dt: float = 0.1,
        stop_lines: list[StopLine] | None = None,
        give_ways: list[GiveWay] | None = None,
        flows: list[Flow] | None = None,
        time_limit: float = 60.0,
        cruise_speed: float = 15.0,
        yield_zones: list[tuple[float, float]] | None = None,
    ):
        self.road = road
        self.ego = ego
        self.route = route
        self.lanes = lanes
        self.ego_paths = ego_paths
        self.rng = rng
        self.dt = dt
        self.stop_lines = stop_lines or []
        for i, line in enumerate(self.stop_lines):
            line.index = i
        self.give_ways = give_ways or []
        #: route intervals where forcing priority traffic to brake is failing to yield
        self.yield_zones = list(yield_zones or []) + [gw.zone for gw in self.give_ways]
        self.flows = flows or []
        self.time_limit = time_limit
        self.cruise_speed = cruise_speed
        self.time = 0.0
        self.served_stops: set[int] = set()
        self.route_s = float(route.project(ego.position)[0][0])
        self.max_route_s = self.route_s
        self.events = WorldEvents()
        self.agents: list[Agent] = []
        self.paths: list[Path] = []  # distinct NPC paths, for batched projection

    # --- population --------------------------------------------------------------------------
    def add_agent(self, agent: Agent) -> Agent:
        self.agents.append(agent)
        self.road.vehicles.append(agent)
        if all(agent.path is not p for p in self.paths):
            self.paths.append(agent.path)
        return agent

    def remove_agent(self, agent: Agent) -> None:
        self.agents.remove(agent)
        self.road.vehicles.remove(agent)

    def populate_flow(self, flow: Flow, idm: IDM = DEFAULT_IDM) -> None:
        """Fill a flow's path with vehicles at their entry spacing, as if it had been running."""
        s = flow.path.length
        while True:
            v = float(self.rng.uniform(*flow.speed))
            s -= v * float(self.rng.uniform(*flow.headway))
            if s < 0:
                break
            self.add_agent(self._flow_agent(flow, s, v, idm))
        flow.next_entry = float(self.rng.uniform(0.0, flow.headway[0]))

    def _flow_agent(self, flow: Flow, s: float, v: float, idm: IDM) -> Agent:
        return Agent(
            self.road, flow.path, s, v, desired_speed=v, priority=flow.priority,
            obeys_stops=flow.obeys_stops, idm=idm,
        )

    # --- queries -----------------------------------------------------------------------------
    def served(self, line: StopLine) -> bool:
        return line.index in self.served_stops

    def positions(self) -> np.ndarray:
        """Positions of ``[ego] + agents``, ``[1 + N, 2]``."""
        return np.array([self.ego.position] + [a.position for a in self.agents], dtype=np.float64)

    def headings(self) -> np.ndarray:
        return np.array([self.ego.heading] + [a.heading for a in self.agents], dtype=np.float64)

    def speeds(self) -> np.ndarray:
        return np.array([self.ego.speed] + [a.speed for a in self.agents], dtype=np.float64)

    def lengths(self) -> np.ndarray:
        return np.array([self.ego.LENGTH] + [a.LENGTH for a in self.agents], dtype=np.float64)

    def nearest_agents(self, radius: float, count: int) -> list[int]:
        """Indices into :attr:`agents` of the ``count`` agents nearest to the ego (centre to
        centre) within ``radius`` metres, nearest first: what the ego perceives. The
        observation's object list and the expert read the same set, so every label is a
        function of what the learner sees."""
        if not self.agents:
            return []
        dist = np.linalg.norm(self.positions()[1:] - self.ego.position, axis=1)
        return [int(i) for i in np.argsort(dist, kind="stable") if dist[i] < radius][:count]

    def timed_out(self) -> bool:
        return self.time >= self.time_limit

    def route_done(self) -> bool:
        return self.max_route_s >= self.route.length - 1.0

    # --- dynamics ----------------------------------------------------------------------------
    def step(self, action: np.ndarray) -> WorldEvents:
        """Advance one frame with the ego ``action = [acceleration, steering]``."""
        self.events = WorldEvents()
        self._plan_agents()
        self.ego.act({"acceleration": float(action[0]), "steering": float(action[1])})
        before = self.route_s
        self.ego.step(self.dt)
        for agent in self.agents:
            agent.step(self.dt)
        self.time += self.dt
        s, _ = self.route.project(self.ego.position, s_hint=before, window=30.0)
        self.route_s = float(s[0])
        self.max_route_s = max(self.max_route_s, self.route_s)
        self._stop_lines(before)
        self._collisions()
        self._flows()
        return self.events

    def _plan_agents(self) -> None:
        if not self.agents:
            return
        pos, head, speed, length = self.positions(), self.headings(), self.speeds(), self.lengths()
        for path in self.paths:
            members = [i for i, a in enumerate(self.agents) if a.path is path and not a.static]
            if not members:
                continue
            s_all, lat_all = path.project(pos)
            on = np.abs(lat_all) < LANE_CAPTURE
            rel_heading = head - path.heading(s_all)
            along = speed * np.cos(rel_heading)
            # something crossing the lane (more than 30° off its direction) is braked for only if
            # it will still be in the lane when the NPC gets there
            v_lat = speed * np.sin(rel_heading)
            crossing = np.abs(np.sin(rel_heading)) > 0.5
            # a vehicle heading against the lane counts only with its centre well inside it
            on &= (along > -0.5) | (np.abs(lat_all) < ONCOMING_CAPTURE)
            with np.errstate(divide="ignore", invalid="ignore"):
                t_clear = np.where(np.abs(v_lat) > 0.3, (np.sign(v_lat) * LANE_CAPTURE - lat_all) / v_lat, np.inf)
            # one row per member: what lies ahead of it on its path ([member, ego + agents])
            own = np.array(members) + 1  # rows of the members in the [ego] + agents arrays
            s_m = np.array([[self.agents[i].s] for i in members], dtype=np.float64)
            ahead = on & (s_all > s_m)
            ahead[np.arange(len(members)), own] = False  # not itself
            ahead &= s_all - s_m < 120.0
            t_arrive = (s_all - s_m - (length + length[own, None]) / 2.0) / np.maximum(speed[own, None], 0.1)
            ahead &= ~crossing | (t_clear > t_arrive - CROSSING_SLACK)
            nearest = np.where(ahead, s_all, np.inf).argmin(axis=1)
            has_leader = ahead.any(axis=1)
            for r, i in enumerate(members):
                agent = self.agents[i]
                acc = self._agent_free_acc(agent)
                agent.leader_is_ego = False
                if has_leader[r]:
                    k = int(nearest[r])
                    gap = s_all[k] - agent.s - (length[k] + agent.LENGTH) / 2.0
                    lead_acc = idm_acceleration(agent.idm, agent.speed, self._desired(agent), gap, max(along[k], 0.0) if k else along[k])
                    if lead_acc < acc:
                        acc = lead_acc
                        agent.leader_is_ego = k == 0
                if agent.priority and agent.leader_is_ego and acc < -FORCED_BRAKE:
                    self.events.forced_brakes.append(agent)
                agent.acceleration = acc

    def _desired(self, agent: Agent) -> float:
        return min(agent.desired_speed, float(agent.path.speed_limit(agent.s)) * 1.05)

    def _agent_free_acc(self, agent: Agent) -> float:
        acc = idm_acceleration(agent.idm, agent.speed, self._desired(agent))
        decel = agent.brake_event_active(self.time)
        if decel is not None:
            acc = -decel if agent.speed > 0.0 else 0.0
        if agent.obeys_stops:
            for line in self.stop_lines:
                if line.path is not agent.path or line.s < agent.s:
                    continue
                served = line.index in agent.served_stops
                if not line.active(self.time, served):
                    continue
                gap = line.s - agent.s - agent.LENGTH / 2.0
                if line.kind == STOP_SIGN and gap < STOP_ZONE and agent.speed < STOP_SPEED:
                    agent.served_stops.add(line.index)
                    continue
                stopping = agent.speed**2 / (2.0 * agent.idm.b_comf)
                if line.kind != STOP_SIGN and line.state(self.time) == "yellow" and gap < stopping:
                    continue  # too close to stop for a yellow: go through
                acc = min(acc, idm_acceleration(agent.idm, agent.speed, self._desired(agent), gap + agent.idm.min_gap - 1.0, 0.0))
        return acc

    def _stop_lines(self, s_before: float) -> None:
        front = self.route_s + self.ego.LENGTH / 2.0
        for line in self.stop_lines:
            if line.path is not self.route:
                continue
            if line.kind == STOP_SIGN and line.s - STOP_ZONE <= front <= line.s + 0.5 and self.ego.speed < STOP_SPEED:
                self.served_stops.add(line.index)
            if s_before + self.ego.LENGTH / 2.0 < line.s <= front:
                self.events.crossed_stop_lines.append(line)

    def _collisions(self) -> None:
        ego = self.ego
        for agent in self.agents:
            d = agent.position - ego.position
            if d @ d > ((agent.diagonal + np.hypot(ego.LENGTH, ego.WIDTH)) / 2.0) ** 2:
                continue
            if boxes_overlap(ego.position, ego.heading, ego.LENGTH, ego.WIDTH, agent.position, agent.heading, agent.LENGTH, agent.WIDTH):
                self.events.collisions.append(agent)

    def _flows(self) -> None:
        for agent in [a for a in self.agents if a.kind == VEHICLE and a.s > a.path.length]:
            self.remove_agent(agent)
        for flow in self.flows:
            if self.time < flow.next_entry:
                continue
            first = min((a.s for a in self.agents if a.path is flow.path), default=np.inf)
            if first < 12.0:
                continue  # the entry is still occupied: wait
            v = float(self.rng.uniform(*flow.speed))
            self.add_agent(self._flow_agent(flow, 0.0, v, DEFAULT_IDM))
            flow.next_entry = self.time + float(self.rng.uniform(*flow.headway))


def boxes_overlap(p1, h1, l1, w1, p2, h2, l2, w2) -> bool:
    """Whether two oriented rectangles overlap (separating-axis test)."""
    axes = np.array([[np.cos(h1), np.sin(h1)], [-np.sin(h1), np.cos(h1)], [np.cos(h2), np.sin(h2)], [-np.sin(h2), np.cos(h2)]])
    half1 = np.array([l1 / 2.0, w1 / 2.0])
    half2 = np.array([l2 / 2.0, w2 / 2.0])
    d = np.asarray(p2) - np.asarray(p1)
    proj_d = np.abs(axes @ d)
    r1 = np.abs(axes @ axes[:2].T) @ half1
    r2 = np.abs(axes @ axes[2:].T) @ half2
    return bool(np.all(proj_d <= r1 + r2))
