"""Waypoint controller: (waypoints, target speed) → (acceleration, steering).

One controller drives the expert and every learned policy, so that a plan is judged by the same
tracking whoever made it. Lateral control is pure pursuit on the waypoint polyline, inverted
through highway-env's bicycle model (heading rate ``v·sin β / (L/2)`` with slip
``β = atan(tan δ / 2)``, so a path curvature ``κ`` needs ``δ = atan(2·tan(asin(κL/2)))``).
Longitudinal control is proportional on the target speed with a standstill hold.

Example:
    >>> import numpy as np
    >>> from dell_rl.control import WaypointController
    >>> ctrl = WaypointController()
    >>> straight = np.stack([np.arange(1, 11) * 2.5, np.zeros(10)], axis=1)
    >>> acc, steer = ctrl(straight, target_speed=10.0, speed=8.0)
    >>> bool(acc > 0), abs(float(steer)) < 1e-6
    (True, True)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dell_rl.data.keys import ACCELERATION_RANGE, STEERING_RANGE  # the contract's action bounds

#: highway-env's vehicle length, the wheelbase of its bicycle model
WHEELBASE = 5.0


@dataclass
class WaypointController:
    """Pure-pursuit steering and proportional speed control.

    Args:
        speed_gain: acceleration per m/s of speed error (1/s).
        lookahead_time: pure-pursuit look-ahead distance per m/s of speed (s).
        min_lookahead, max_lookahead: bounds of the look-ahead distance (m).
        stop_speed: below this target speed (m/s) the controller brakes to a standstill.
    """

    speed_gain: float = 2.0
    lookahead_time: float = 0.6
    min_lookahead: float = 3.0
    max_lookahead: float = 15.0
    stop_speed: float = 0.5

    def __call__(self, waypoints, target_speed: float, speed: float) -> np.ndarray:
        """Action ``[acceleration, steering]`` (float32) for waypoints in the ego frame."""
        return np.array(
            [self.acceleration(target_speed, speed), self.steering(waypoints, speed)],
            dtype=np.float32,
        )

    def acceleration(self, target_speed: float, speed: float) -> float:
        if target_speed < self.stop_speed and speed < 2.0:
            acc = -max(2.0, 4.0 * speed)  # hold the standstill firmly
        else:
            acc = self.speed_gain * (target_speed - speed)
        return float(min(max(acc, ACCELERATION_RANGE[0]), ACCELERATION_RANGE[1]))

    def steering(self, waypoints, speed: float) -> float:
        pts = np.asarray(waypoints, dtype=np.float64).reshape(-1, 2)
        target = self._lookahead_point(pts, speed)
        if target is None:
            return 0.0
        dist2 = float(target @ target)
        curvature = 2.0 * target[1] / dist2
        sin_beta = min(max(curvature * WHEELBASE / 2.0, -0.999), 0.999)
        steer = np.arctan(2.0 * np.tan(np.arcsin(sin_beta)))
        return float(min(max(steer, STEERING_RANGE[0]), STEERING_RANGE[1]))

    def _lookahead_point(self, pts: np.ndarray, speed: float) -> np.ndarray | None:
        """The point at the look-ahead distance along the polyline origin → waypoints.

        Past the last waypoint the polyline is extended along its last segment, so a short plan
        (low speed) still gives a direction; a plan that stays within 0.5 m gives none.
        """
        poly = np.concatenate([np.zeros((1, 2)), pts], axis=0)
        seg = np.diff(poly, axis=0)
        seg_len = np.linalg.norm(seg, axis=1)
        total = float(seg_len.sum())
        if np.linalg.norm(pts, axis=1).max() < 0.5:
            return None
        lookahead = float(min(max(self.lookahead_time * speed, self.min_lookahead), self.max_lookahead))
        if total >= lookahead:
            cum = np.concatenate([[0.0], np.cumsum(seg_len)])
            i = int(np.searchsorted(cum, lookahead, side="right") - 1)
            i = min(i, len(seg) - 1)
            frac = (lookahead - cum[i]) / max(seg_len[i], 1e-9)
            return poly[i] + frac * seg[i]
        nonzero = np.nonzero(seg_len > 1e-3)[0]
        last = seg[nonzero[-1]] / seg_len[nonzero[-1]]
        return poly[-1] + (lookahead - total) * last
