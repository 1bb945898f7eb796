"""Non-player agents: vehicles that follow a :class:`~dell_rl.world.path.Path` with IDM.

An :class:`Agent` is a highway-env :class:`~highway_env.vehicle.kinematics.Vehicle` (so that
highway-env's observations, rendering and collision geometry work on it) whose motion is
constrained to its path: arc length ``s`` advances with an IDM acceleration chosen by the
:class:`~dell_rl.world.world.World`; position and heading follow the path. This keeps NPCs on
their lanes without highway-env's per-step closest-lane search over the whole network.

Example:
    >>> from dell_rl.world.agents import IDM, idm_acceleration
    >>> round(idm_acceleration(IDM(), speed=10.0, desired=10.0), 3)  # free road at v0
    0.0
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.vehicle.kinematics import Vehicle

from dell_rl.world.path import Path

VEHICLE, STALLED, OBSTACLE = "vehicle", "stalled", "obstacle"


@dataclass(frozen=True)
class IDM:
    """Intelligent Driver Model parameters (Treiber et al. 2000)."""

    a_max: float = 2.0  # m/s²
    b_comf: float = 3.0  # m/s²
    headway: float = 1.2  # s
    min_gap: float = 3.0  # m, bumper to bumper
    delta: float = 4.0
    b_max: float = 8.0  # m/s², the strongest braking the model may command


DEFAULT_IDM = IDM()


def idm_acceleration(
    p: IDM, speed: float, desired: float, gap: float | None = None, lead_speed: float = 0.0
) -> float:
    """IDM acceleration for a bumper-to-bumper ``gap`` to a leader at ``lead_speed``."""
    desired = max(desired, 0.1)
    free = 1.0 - (max(speed, 0.0) / desired) ** p.delta
    if speed > desired:  # above the limit: brake towards it rather than the IDM's harsh drop
        free = max(free, -p.b_comf / p.a_max)
    acc = p.a_max * free
    if gap is not None:
        dv = speed - lead_speed
        s_star = p.min_gap + max(0.0, speed * p.headway + speed * dv / (2.0 * (p.a_max * p.b_comf) ** 0.5))
        acc -= p.a_max * (s_star / max(gap, 0.1)) ** 2
    return float(min(max(acc, -p.b_max), p.a_max))


def idm_travel_times(p: IDM, speed: float, desired: float, distances, dt: float = 0.1, horizon: float = 30.0) -> list[float]:
    """Seconds a free-road IDM driver, from ``speed`` towards ``desired``, takes to cover each
    of ``distances`` (m; at most ``horizon`` s). The expert times its passage through a
    give-way conflict with it.

    Example:
        >>> [round(t, 1) for t in idm_travel_times(DEFAULT_IDM, 8.0, 8.0, [7.9, 0.0, 15.9])]  # at 8 m/s
        [1.0, 0.0, 2.0]
    """
    out, t, s, v = {}, 0.0, 0.0, speed
    for i in sorted(range(len(distances)), key=lambda k: distances[k]):
        while s < distances[i] and t < horizon:
            v_new = max(0.0, v + idm_acceleration(p, v, desired) * dt)
            s += (v + v_new) / 2.0 * dt
            v, t = v_new, t + dt
        out[i] = t
    return [out[i] for i in range(len(distances))]


class Agent(Vehicle):
    """A vehicle (or a static obstacle) moving along ``path`` at arc length ``s``.

    Args:
        path: the itinerary.
        s: initial arc length (m).
        speed: initial speed (m/s).
        desired_speed: IDM free-road speed (m/s); the path's limit caps it unless
            ``ignore_limits``.
        kind: ``"vehicle"``, ``"stalled"`` (a vehicle that never moves) or ``"obstacle"``
            (a static object: collisions with it are static collisions).
        priority: the agent has right of way (the ego must yield to it).
        obeys_stops: the agent stops at red lights and stop signs on its path.
        brake_event: ``(t_start, deceleration, hold_s)``: brake hard to a stop at ``t_start``,
            hold ``hold_s`` seconds, then drive on (EmgBrake's lead vehicle).
    """

    def __init__(
        self,
        road,
        path: Path,
        s: float,
        speed: float,
        desired_speed: float | None = None,
        kind: str = VEHICLE,
        priority: bool = False,
        obeys_stops: bool = False,
        brake_event: tuple[float, float, float] | None = None,
        idm: IDM = DEFAULT_IDM,
        length: float = Vehicle.LENGTH,
        width: float = Vehicle.WIDTH,
    ):
        super().__init__(road, path.position(s), float(path.heading(s)), speed)
        self.path = path
        self.s = float(s)
        self.desired_speed = float(desired_speed if desired_speed is not None else speed)
        self.kind = kind
        self.priority = priority
        self.obeys_stops = obeys_stops
        self.brake_event = brake_event
        self.idm = idm
        self.LENGTH = length
        self.WIDTH = width
        self.diagonal = float(np.hypot(length, width))
        self.acceleration = 0.0
        self.leader_is_ego = False
        self.stopped_at: float | None = None  # when a brake event brought it to a stop
        self.served_stops: set[int] = set()  # stop signs it has already stopped at
        self.lane_index = path.lane_index_at(self.s)
        self.lane = road.network.get_lane(self.lane_index) if self.lane_index else None
        if kind != VEHICLE:
            self.speed = 0.0

    @property
    def static(self) -> bool:
        return self.kind != VEHICLE

    def step(self, dt: float) -> None:
        if self.static:
            return
        a = self.acceleration
        v0 = self.speed
        v1 = max(0.0, v0 + a * dt)
        ds = (v0 + v1) / 2.0 * dt if a >= 0 or v0 + a * dt >= 0 else v0 * v0 / (2.0 * -a)
        self.s += ds
        self.speed = v1
        self.position = self.path.position(self.s)
        self.heading = float(self.path.heading(self.s))
        self.action = {"steering": 0.0, "acceleration": a}
        lane_index = self.path.lane_index_at(self.s)
        if lane_index != self.lane_index and lane_index is not None:
            self.lane_index = lane_index
            self.lane = self.road.network.get_lane(lane_index)

    def act(self, action=None) -> None:  # the world chooses the acceleration
        pass

    def brake_event_active(self, t: float) -> float | None:
        """The deceleration a brake event imposes at time ``t`` (None when none is active)."""
        if self.brake_event is None:
            return None
        t0, decel, hold = self.brake_event
        if t < t0:
            return None
        if self.stopped_at is None:
            if self.speed > 0.05:
                return decel
            self.stopped_at = t
        return decel if t - self.stopped_at < hold else None
