"""Traffic rules of a scenario: traffic lights, stop lines, give-way conflicts.

Example:
    >>> from dell_rl.world.regulations import TrafficLight
    >>> light = TrafficLight(green=5.0, yellow=3.0, red=4.0, offset=0.0)
    >>> [light.state(t) for t in (0.0, 6.0, 9.0, 12.5)]
    ['green', 'yellow', 'red', 'green']
"""

from __future__ import annotations

from dataclasses import dataclass

from dell_rl.world.path import Path

GREEN, YELLOW, RED = "green", "yellow", "red"
STOP_SIGN, LIGHT = "stop_sign", "light"


@dataclass(frozen=True)
class TrafficLight:
    """A fixed-time signal cycling green → yellow → red, shifted by ``offset`` seconds."""

    green: float
    yellow: float
    red: float
    offset: float = 0.0

    def state(self, t: float) -> str:
        phase = (t + self.offset) % (self.green + self.yellow + self.red)
        if phase < self.green:
            return GREEN
        return YELLOW if phase < self.green + self.yellow else RED

    def time_to_green(self, t: float) -> float:
        cycle = self.green + self.yellow + self.red
        phase = (t + self.offset) % cycle
        return 0.0 if phase < self.green else cycle - phase


@dataclass
class StopLine:
    """A stop line across ``path`` at arc length ``s``: a stop sign or a traffic light.

    A stop sign is served once the vehicle has stood still (speed below
    :data:`STOP_SPEED`) with its front within :data:`STOP_ZONE` metres before the line.
    """

    path: Path
    s: float
    kind: str
    light: TrafficLight | None = None
    index: int = 0

    def active(self, t: float, served: bool = False) -> bool:
        """Whether the line currently forbids crossing."""
        if self.kind == STOP_SIGN:
            return not served
        return self.light.state(t) != GREEN

    def state(self, t: float) -> str:
        return self.light.state(t) if self.light is not None else STOP_SIGN


STOP_ZONE = 6.0  # m before a stop-sign line where the stop must happen
STOP_SPEED = 0.3  # m/s that counts as standing still


@dataclass(frozen=True)
class Conflict:
    """Where the ego route meets a priority path: route ``[s_in, s_out]`` ↔ path ``[p_in, p_out]``.

    ``kind`` is ``"cross"`` (paths cross) or ``"merge"`` (the ego joins the priority path and
    must leave a gap behind it).
    """

    s_in: float
    s_out: float
    path: Path
    p_in: float
    p_out: float
    kind: str = "cross"


@dataclass(frozen=True)
class GiveWay:
    """A give-way line on the route at ``s_line``; the conflicts it guards; the zone in which
    forcing a priority vehicle to brake counts as failing to yield."""

    s_line: float
    conflicts: tuple[Conflict, ...]
    zone: tuple[float, float]


def find_conflict(route: Path, path: Path, reach: float = 3.2) -> Conflict | None:
    """Where ``route`` comes within ``reach`` m of ``path``'s centreline, as a :class:`Conflict`.

    If the route joins ``path`` (comes within 0.5 m of its centre, as when turning into a lane
    or entering a roundabout) it is a ``"merge"`` ending there; otherwise a ``"cross"``.
    """
    import numpy as np

    s_route = np.arange(0.0, route.length, 0.5)
    s_p, lat = path.project(route.position(s_route))
    near = (np.abs(lat) < reach) & (s_p > 0.0) & (s_p < path.length)
    idx = np.nonzero(near)[0]
    if not len(idx):
        return None
    first = int(idx[0])
    run = near[first:]
    run = run[: int(np.argmin(run))] if not run.all() else run  # the first stretch near the path
    stretch = slice(first, first + len(run))
    aligned = np.cos(route.heading(s_route[stretch]) - path.heading(s_p[stretch])) > 0.95
    inside = np.nonzero((np.abs(lat[stretch]) < 0.5) & aligned)[0]
    if len(inside):  # the route joins the path, driving along it (it may leave later): a merge
        last = first + int(inside[0])
        return Conflict(float(s_route[first]), float(s_route[last]), path, float(s_p[first]), float(s_p[last]), "merge")
    last = int(idx[-1])
    return Conflict(float(s_route[first]), float(s_route[last]), path, float(s_p[idx].min()), float(s_p[idx].max()), "cross")
