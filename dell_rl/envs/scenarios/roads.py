"""Road-building helpers shared by the scenarios: highway-env lanes and their :class:`Path` s.

Example:
    >>> import numpy as np
    >>> from dell_rl.envs.scenarios.roads import RoadBuilder
    >>> rb = RoadBuilder(np.random.default_rng(0))
    >>> lanes = rb.straight_road("a", "b", (0, 0), length=100.0, lanes=2, speed_limit=20.0)
    >>> len(lanes), lanes[1].points[0].tolist()
    (2, [0.0, 4.0])
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from highway_env.road.lane import AbstractLane, LineType, StraightLane
from highway_env.road.road import Road, RoadNetwork

from dell_rl.world.path import DASHED, NONE, SOLID, Path

LANE_WIDTH = 4.0
_HW_LINES = {SOLID: LineType.CONTINUOUS, DASHED: LineType.STRIPED, NONE: LineType.NONE}


class RoadBuilder:
    """Accumulates highway-env lanes into a network and returns matching paths."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.network = RoadNetwork()
        self.surfaces: list[Path] = []  # every drivable lane, for the BEV and off-road tests

    def add(self, start: str, end: str, lane: AbstractLane) -> tuple[str, str, int]:
        self.network.add_lane(start, end, lane)
        return (start, end, len(self.network.graph[start][end]) - 1)

    def straight_road(
        self,
        start: str,
        end: str,
        origin: Sequence[float],
        length: float,
        lanes: int,
        speed_limit: float,
        heading: float = 0.0,
        speed_limits: list[tuple[float, float]] | None = None,
        outer_lines: tuple[str, str] = (SOLID, SOLID),
    ) -> list[Path]:
        """``lanes`` parallel straight lanes from ``origin``; lane 0 rightmost, the others to its left.

        ``outer_lines`` are the (left, right) borders of the whole road.
        """
        origin = np.asarray(origin, dtype=float)
        d = np.array([np.cos(heading), np.sin(heading)])
        left = np.array([-d[1], d[0]])
        out = []
        for i in range(lanes):
            a = origin + left * LANE_WIDTH * i
            lines = (outer_lines[0] if i == lanes - 1 else DASHED, outer_lines[1] if i == 0 else NONE)
            lane = StraightLane(
                a, a + d * length, width=LANE_WIDTH,
                line_types=(_HW_LINES[lines[1]], _HW_LINES[lines[0]]), speed_limit=speed_limit,
            )
            index = self.add(start, end, lane)
            out.append(self.path([lane], [index], lines=lines, speed_limits=speed_limits or [(0.0, speed_limit)]))
        return out

    def path(self, lanes, indices, surface: bool = True, **kw) -> Path:
        """A path along highway-env ``lanes``; ``surface`` adds it to the drivable surfaces."""
        p = Path.from_lanes(lanes, indices, **kw)
        if surface:
            self.surfaces.append(p)
        return p

    def road(self) -> Road:
        return Road(network=self.network, np_random=None, record_history=False)
