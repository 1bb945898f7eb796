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
