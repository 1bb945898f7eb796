"""Infraction monitor and Bench2Drive-style driving score.

Driving score of a route = route completion (%) × Π penalty^count over its infractions;
success = the route completed with no infraction. The penalties are Bench2Drive's
(:data:`PENALTIES`); two infractions are ours, each for a documented reason:

* ``speeding`` (0.9): TSign's speed limits would otherwise not be scored at all. Counted once
  per continuous spell of more than 1 s above ``limit · 1.1 + 1 m/s``.
* ``off_road`` (no multiplier): leaving the drivable area ends the episode, so its cost is
  already in the route completion (Bench2Drive multiplies by the fraction driven on route,
  which is the same thing when the episode stops there); it still forbids success.

Collisions, leaving the road and completing the route end the episode (``terminated``); the
scenario's time limit ends it as ``truncated`` with the ``timeout`` penalty.

Example:
    >>> from dell_rl.envs.scoring import driving_score
    >>> driving_score(100.0, {"collision_vehicle": 1})
    60.0
    >>> round(driving_score(80.0, {"red_light": 1, "stop_sign": 1}), 2)
    44.8
"""

from __future__ import annotations

from collections import Counter

from dell_rl.world.regulations import LIGHT, RED, STOP_SIGN
from dell_rl.world.world import World, WorldEvents

PENALTIES: dict[str, float] = {
    "collision_vehicle": 0.60,
    "collision_static": 0.65,
    "red_light": 0.70,
    "stop_sign": 0.80,
    "fail_to_yield": 0.70,
    "timeout": 0.70,
    "speeding": 0.90,
    "off_road": 1.00,
}
ENDS_EPISODE = ("collision_vehicle", "collision_static", "off_road")
SPEEDING_TOLERANCE = (1.1, 1.0)  # factor, m/s
SPEEDING_SECONDS = 1.0
OFF_ROAD_MARGIN = 1.0  # m beyond the lane border


def driving_score(route_completion: float, counts: dict[str, int]) -> float:
    """Bench2Drive driving score (percent) from route completion (percent) and infraction counts."""
    score = float(route_completion)
    for name, n in counts.items():
        if name not in PENALTIES:
            raise KeyError(f"unknown infraction {name!r}; known: {', '.join(PENALTIES)}")
        score *= PENALTIES[name] ** n
    return score


class InfractionMonitor:
    """Turns world events into infractions, once per event, and scores the episode."""

    def __init__(self, world: World):
        self.world = world
        self.counts: Counter[str] = Counter()
        self._speeding_for = 0.0
        self._speeding_counted = False
        self._yield_counted: set[int] = set()
        self.ended_by: str | None = None
        self._last_road = 0  # the lane the ego was last found on: asked first

    def update(self, events: WorldEvents) -> list[str]:
        """Infractions of one simulation frame."""
        w = self.world
        found: list[str] = []
        for agent in events.collisions:
            found.append("collision_static" if agent.kind == "obstacle" else "collision_vehicle")
        for line in events.crossed_stop_lines:
            if line.kind == STOP_SIGN and not w.served(line):
                found.append("stop_sign")
            elif line.kind == LIGHT and line.light.state(w.time) == RED:
                found.append("red_light")
        for i, (start, end) in enumerate(w.yield_zones):
            if start <= w.route_s <= end and events.forced_brakes and i not in self._yield_counted:
                found.append("fail_to_yield")
                self._yield_counted.add(i)
        found += self._speeding()
        if not w.route_done() and not self._on_road():
            found.append("off_road")
        for name in found:
            self.counts[name] += 1
            if name in ENDS_EPISODE and self.ended_by is None:
                self.ended_by = name
        return found

    def _speeding(self) -> list[str]:
        w = self.world
        limit = float(w.route.speed_limit(w.route_s))
        factor, extra = SPEEDING_TOLERANCE
        if w.ego.speed > limit * factor + extra:
            self._speeding_for += w.dt
            if self._speeding_for > SPEEDING_SECONDS and not self._speeding_counted:
                self._speeding_counted = True
                return ["speeding"]
        else:
            self._speeding_for = 0.0
            self._speeding_counted = False
        return []

    def _on_road(self) -> bool:
        lanes = self.world.lanes
        position = self.world.ego.position
        if not lanes:
            return False
        order = [self._last_road] + [i for i in range(len(lanes)) if i != self._last_road]
        for i in order:
            s, lat = lanes[i].project(position)
            if -3.0 <= s[0] <= lanes[i].length + 3.0 and abs(lat[0]) <= lanes[i].width / 2.0 + OFF_ROAD_MARGIN:
                self._last_road = i
                return True
        return False

    def timeout(self) -> None:
        self.counts["timeout"] += 1

    @property
    def route_completion(self) -> float:
        w = self.world
        return 100.0 * min(1.0, max(0.0, w.max_route_s) / w.route.length) if not w.route_done() else 100.0

    def summary(self) -> dict:
        rc = self.route_completion
        counts = dict(self.counts)
        return {
            "route_completion": rc,
            "driving_score": driving_score(rc, counts),
            "success": bool(self.world.route_done() and not counts),
            "infraction_counts": counts,
        }
