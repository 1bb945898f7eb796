"""Paths: dense polylines with an arc-length coordinate, vectorised projection and sampling.

Every lane, NPC itinerary and ego route of the scenario suite is a :class:`Path` built from
highway-env lanes (straight, circular, sine), so the simulator's road network and our own fast
geometry always agree. Projection of many points at once is plain numpy work, which replaces
highway-env's per-pair Python loops (`Road.neighbour_vehicles`) on the hot path.

Example:
    >>> import numpy as np
    >>> from highway_env.road.lane import StraightLane
    >>> from dell_rl.world.path import Path
    >>> p = Path.from_lanes([StraightLane([0, 0], [100, 0])])
    >>> s, lat = p.project(np.array([[10.0, 1.5], [50.0, -2.0]]))
    >>> np.round(s, 3).tolist(), np.round(lat, 3).tolist()
    ([10.0, 50.0], [1.5, -2.0])
"""

from __future__ import annotations

from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

SOLID, DASHED, NONE = "solid", "dashed", "none"


@dataclass
class Path:
    """A polyline ``points[M, 2]`` with cumulative arc length ``s[M]`` (m).

    Attributes:
        width: lane width (m), for the drivable area and on-lane tests.
        lines: line type of the (left, right) border, for the BEV lane-line layer.
        speed_limits: ``[(s_start, limit_m_s), ...]`` sorted by ``s_start``.
        lane_indices / lane_starts: the highway-env lanes the path runs along and the
            arc length where each begins (to keep ``Vehicle.lane_index`` right cheaply).
    """

    points: np.ndarray
    width: float = 4.0
    lines: tuple[str, str] = (DASHED, DASHED)
    speed_limits: list[tuple[float, float]] = field(default_factory=lambda: [(0.0, 20.0)])
    lane_indices: list = field(default_factory=list)
    lane_starts: np.ndarray | None = None
    name: str = ""

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=np.float64)
        keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6])
        self.points = pts[keep]
        seg = np.diff(self.points, axis=0)
        self.seg = seg
        self.seg_len = np.linalg.norm(seg, axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(self.seg_len)])
        self.length = float(self.s[-1])
        self.seg_dir = seg / self.seg_len[:, None]
        self.seg_heading = np.arctan2(seg[:, 1], seg[:, 0])
        self._limit_s = np.array([z[0] for z in self.speed_limits])
        self._limit_v = np.array([z[1] for z in self.speed_limits])
        # plain-Python copies for the scalar fast paths (NPC stepping calls them per frame)
        self._s_list = self.s.tolist()
        self._pt_list = self.points.tolist()
        self._dir_list = self.seg_dir.tolist()
        self._heading_list = self.seg_heading.tolist()
        self._limit_s_list = self._limit_s.tolist()
        self._limit_v_list = self._limit_v.tolist()
        self._lane_starts_list = [] if self.lane_starts is None else np.asarray(self.lane_starts).tolist()

    # --- construction ------------------------------------------------------------------------
    @classmethod
    def from_lanes(
        cls,
        lanes: Sequence,
        lane_indices: Sequence | None = None,
        step: float = 1.0,
        **kwargs,
    ) -> Path:
        """Sample highway-env lanes end to end every ``step`` metres."""
        pts, starts, total = [], [], 0.0
        for lane in lanes:
            straight = type(lane).__name__ == "StraightLane"  # exact with its two ends
            n = 2 if straight else max(2, int(np.ceil(lane.length / step)) + 1)
            ss = np.linspace(0.0, lane.length, n)
            lane_pts = np.array([lane.position(si, 0.0) for si in ss])
            if pts:
                lane_pts = lane_pts[1:] if np.linalg.norm(lane_pts[0] - pts[-1][-1]) < 1e-3 else lane_pts
            starts.append(total)
            total += float(lane.length)
            pts.append(lane_pts)
        kwargs.setdefault("width", float(getattr(lanes[0], "width", 4.0)))
        return cls(
            np.concatenate(pts),
            lane_indices=list(lane_indices or []),
            lane_starts=np.array(starts),
            **kwargs,
        )

    def reversed(self, **kwargs) -> Path:
        """The same centreline driven the other way."""
        kw = dict(width=self.width, lines=self.lines[::-1], speed_limits=self.speed_limits)
        kw.update(kwargs)
        return Path(self.points[::-1].copy(), **kw)

    # --- queries -----------------------------------------------------------------------------
    def _locate(self, s):
        s = np.minimum(np.maximum(np.asarray(s, dtype=np.float64), 0.0), self.length)
        i = np.minimum(np.maximum(np.searchsorted(self.s, s, side="right") - 1, 0), len(self.seg_len) - 1)
        return i, s - self.s[i]

    def _segment(self, s: float) -> int:
        return min(max(bisect_right(self._s_list, s) - 1, 0), len(self._dir_list) - 1)

    def position(self, s, lat=0.0) -> np.ndarray:
        """World position at arc length ``s`` and signed lateral offset ``lat`` (left > 0).

        Beyond the ends the path is extended along its end segments.
        """
        if isinstance(s, (float, int)) and isinstance(lat, (float, int)):
            i = self._segment(s)
            (px, py), (dx, dy) = self._pt_list[i], self._dir_list[i]
            ds = s - self._s_list[i]
            return np.array([px + dx * ds - dy * lat, py + dy * ds + dx * lat])
        s_arr = np.asarray(s, dtype=np.float64)
        i = np.minimum(np.maximum(np.searchsorted(self.s, s_arr, side="right") - 1, 0), len(self.seg_len) - 1)
        ds = s_arr - self.s[i]
        d = self.seg_dir[i]
        normal = np.stack([-d[..., 1], d[..., 0]], axis=-1)
        lat = np.asarray(lat, dtype=np.float64)
        return self.points[i] + d * ds[..., None] + normal * lat[..., None]

    def heading(self, s) -> np.ndarray:
        if isinstance(s, (float, int)):
            return self._heading_list[self._segment(min(max(s, 0.0), self.length))]
        i, _ = self._locate(s)
        return self.seg_heading[i]

    def speed_limit(self, s) -> np.ndarray:
        if isinstance(s, (float, int)):
            return self._limit_v_list[max(bisect_right(self._limit_s_list, s) - 1, 0)]
        j = np.maximum(np.searchsorted(self._limit_s, np.asarray(s), side="right") - 1, 0)
        return self._limit_v[j]

    def next_speed_limit(self, s: float) -> tuple[float, float]:
        """(limit, distance) of the next change of limit after ``s``; (current, inf) if none."""
        j = int(np.searchsorted(self._limit_s, s, side="right"))
        if j >= len(self._limit_s):
            return float(self.speed_limit(s)), float("inf")
        return float(self._limit_v[j]), float(self._limit_s[j] - s)

    def lane_index_at(self, s: float):
        if not self.lane_indices:
            return None
        j = min(max(bisect_right(self._lane_starts_list, s) - 1, 0), len(self.lane_indices) - 1)
        return self.lane_indices[j]

    def project(self, xy: np.ndarray, s_hint=None, window: float | None = None):
        """Arc length and signed lateral offset of points ``xy[N, 2]`` (vectorised).

        With ``s_hint`` and ``window`` only segments within ``window`` of the hint are searched
        (for self-approaching paths such as a roundabout loop).
        """
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        rel = xy[:, None, :] - self.points[None, :-1, :]
        t = np.einsum("nmk,mk->nm", rel, self.seg_dir)
        t_c = np.minimum(np.maximum(t, 0.0), self.seg_len)
        # extend the two end segments so points beyond the ends project linearly
        if len(self.seg_len) == 1:
            t_c[:, 0] = t[:, 0]
        else:
            t_c[:, 0] = np.minimum(t[:, 0], self.seg_len[0])
            t_c[:, -1] = np.maximum(t[:, -1], 0.0)
        foot = self.points[None, :-1, :] + t_c[..., None] * self.seg_dir[None]
        d2 = ((xy[:, None, :] - foot) ** 2).sum(-1)
        if s_hint is not None and window is not None:
            hint = np.asarray(s_hint, dtype=np.float64).reshape(-1, 1)
            far = (hint < self.s[None, :-1] - window) | (hint > self.s[None, 1:] + window)
            d2 = np.where(far, np.inf, d2)
        j = d2.argmin(axis=1)
        n = np.arange(len(xy))
        s = self.s[j] + t_c[n, j]
        cross = self.seg_dir[j, 0] * rel[n, j, 1] - self.seg_dir[j, 1] * rel[n, j, 0]
        return s, cross
