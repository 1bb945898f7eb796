"""Traffic lights, stop lines and conflict detection between a route and a priority path."""

import numpy as np
import pytest
from highway_env.road.lane import CircularLane, StraightLane

from dell_rl.world.path import Path
from dell_rl.world.regulations import (
    GREEN,
    LIGHT,
    RED,
    STOP_SIGN,
    YELLOW,
    StopLine,
    TrafficLight,
    find_conflict,
)


def straight(a, b, step=1.0):
    return Path.from_lanes([StraightLane(a, b)], step=step)


class TestTrafficLight:
    def test_cycle(self):
        light = TrafficLight(green=5.0, yellow=2.0, red=3.0)
        t = np.arange(0.0, 20.0, 0.5)
        states = [light.state(x) for x in t]
        expected = [GREEN if x % 10 < 5 else YELLOW if x % 10 < 7 else RED for x in t]
        assert states == expected

    def test_offset_shifts_the_cycle(self):
        light = TrafficLight(green=5.0, yellow=2.0, red=3.0, offset=6.0)
        assert light.state(0.0) == YELLOW  # phase 6
        assert light.state(1.0) == RED  # phase 7
        assert light.state(4.0) == GREEN  # phase 0 of the next cycle

    def test_time_to_green(self):
        light = TrafficLight(green=5.0, yellow=2.0, red=3.0)
        assert light.time_to_green(2.0) == 0.0
        assert light.time_to_green(6.0) == pytest.approx(4.0)
        assert light.time_to_green(9.5) == pytest.approx(0.5)
        for t in np.arange(0.0, 10.0, 0.25):
            assert light.state(t + light.time_to_green(t) + 1e-9) == GREEN


class TestStopLine:
    def test_stop_sign_active_until_served(self):
        line = StopLine(straight([0, 0], [100, 0]), 50.0, STOP_SIGN)
        assert line.active(0.0) and line.active(100.0)
        assert not line.active(0.0, served=True)
        assert line.state(3.0) == STOP_SIGN

    def test_light_active_unless_green(self):
        light = TrafficLight(green=5.0, yellow=2.0, red=3.0)
        line = StopLine(straight([0, 0], [100, 0]), 50.0, LIGHT, light)
        assert not line.active(1.0)
        assert line.active(6.0) and line.active(8.0)
        assert [line.state(t) for t in (1.0, 6.0, 8.0)] == [GREEN, YELLOW, RED]


class TestFindConflict:
    def test_crossing(self):
        route = straight([0, -50], [0, 50])  # northbound through x = 0
        major = straight([-100, 0], [100, 0])  # eastbound along y = 0
        c = find_conflict(route, major, reach=3.2)
        assert c is not None and c.kind == "cross"
        assert c.path is major
        # the route is within reach of the lane on y ∈ [-3.2, 3.2]: s ∈ [46.8, 53.2]
        assert c.s_in == pytest.approx(50.0 - 3.2, abs=1.0)
        assert c.s_out == pytest.approx(50.0 + 3.2, abs=1.0)
        assert c.s_in < 50.0 < c.s_out
        assert c.p_in <= 100.0 <= c.p_out  # the crossing point is at x = 0: s = 100 on the major road
        assert c.p_out - c.p_in < 1.0

    def test_diagonal_crossing(self):
        route = straight([-30, -30], [30, 30])
        major = straight([-100, 0], [100, 0])
        c = find_conflict(route, major)
        assert c.kind == "cross"
        mid = np.hypot(30, 30)
        assert c.s_in < mid < c.s_out
        assert c.p_in < 100.0 < c.p_out

    def test_merge(self):
        """A route that turns into the priority lane and stays on it to its end is a merge,
        ending where the route is within 0.5 m of the lane centre."""
        major = straight([-100, 0], [200, 0])
        turn = CircularLane([20.0, 20.0], 20.0, np.pi, 3 * np.pi / 2.0, clockwise=True)  # (0, 20) → (20, 0)
        approach = StraightLane([0.0, 60.0], [0.0, 20.0])
        exit_lane = StraightLane([20.0, 0.0], [120.0, 0.0])
        route = Path.from_lanes([approach, turn, exit_lane])
        assert np.allclose(route.points[-1], [120.0, 0.0])
        c = find_conflict(route, major)
        assert c is not None and c.kind == "merge"
        assert c.s_in < c.s_out
        _, lat_in = major.project(route.position(c.s_in))
        _, lat_out = major.project(route.position(c.s_out))
        assert abs(lat_in[0]) <= 3.2 + 0.5
        assert abs(lat_out[0]) < 0.5
        assert c.p_in < c.p_out < 120.0 + 100.0

    def test_parallel_far_is_none(self):
        route = straight([0, 0], [100, 0])
        other = straight([0, 10], [100, 10])
        assert find_conflict(route, other) is None

    def test_beyond_the_path_end_is_none(self):
        """The route crosses the line of the path, but past its end."""
        route = straight([0, -50], [0, 50])
        stub = straight([10, 0], [100, 0])
        assert find_conflict(route, stub) is None
