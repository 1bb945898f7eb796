"""Path geometry agrees with highway-env's lanes; projection, sampling and speed-limit zones."""

import numpy as np
import pytest
from highway_env.road.lane import CircularLane, SineLane, StraightLane

from dell_rl.world.path import Path

RADIUS = 30.0
LANES = {
    "straight": StraightLane([0.0, 0.0], [100.0, 30.0]),
    "circle_ccw": CircularLane([0.0, 0.0], RADIUS, 0.0, np.pi / 2.0, clockwise=True),
    "circle_cw": CircularLane([10.0, -5.0], RADIUS, np.pi, np.pi / 2.0, clockwise=False),
    "sine": SineLane([0.0, 0.0], [120.0, 0.0], amplitude=2.0, pulsation=2 * np.pi / 60.0, phase=0.0),
}


def samples(lane, n=300, lat=3.0, seed=0):
    rng = np.random.default_rng(seed)
    s = rng.uniform(0.0, lane.length, n)
    d = rng.uniform(-lat, lat, n)
    xy = np.array([lane.position(a, b) for a, b in zip(s, d, strict=True)])
    return s, d, xy


class TestAgainstHighwayEnv:
    def test_straight_exact(self):
        lane = LANES["straight"]
        path = Path.from_lanes([lane])
        assert path.length == pytest.approx(lane.length, abs=1e-9)
        _, _, xy = samples(lane)
        s, lat = path.project(xy)
        ref = np.array([lane.local_coordinates(p) for p in xy])
        np.testing.assert_allclose(s, ref[:, 0], atol=1e-6)
        np.testing.assert_allclose(lat, ref[:, 1], atol=1e-6)

    @pytest.mark.parametrize("name", ["circle_ccw", "circle_cw"])
    def test_circular(self, name):
        """A 1 m polyline of a 30 m circle: lateral offsets within 1 cm everywhere; arc length
        within 1 cm near the centreline, and within |lat|·step/(2R) (chord projection) beside it."""
        lane = LANES[name]
        path = Path.from_lanes([lane], step=1.0)
        assert path.length == pytest.approx(lane.length, abs=5e-3)
        _, d, xy = samples(lane)
        s, lat = path.project(xy)
        ref = np.array([lane.local_coordinates(p) for p in xy])
        np.testing.assert_allclose(lat, ref[:, 1], atol=1e-2)
        err = np.abs(s - ref[:, 0])
        assert (err <= 3e-3 + np.abs(d) * 1.0 / (2.0 * RADIUS)).all()
        near = np.abs(d) < 0.5
        assert near.any() and err[near].max() < 1e-2

    def test_finer_step_is_more_exact(self):
        lane = LANES["circle_ccw"]
        _, _, xy = samples(lane)
        ref = np.array([lane.local_coordinates(p) for p in xy])
        errs = [np.abs(Path.from_lanes([lane], step=st).project(xy)[0] - ref[:, 0]).max() for st in (2.0, 0.5)]
        assert errs[1] < errs[0] / 3.0

    def test_sine_lateral(self):
        """highway-env's SineLane.local_coordinates is itself approximate (a straight-lane frame
        minus the sine), so agreement is looser here."""
        lane = LANES["sine"]
        path = Path.from_lanes([lane], step=0.5)
        _, _, xy = samples(lane, lat=1.0)
        _, lat = path.project(xy)
        ref = np.array([lane.local_coordinates(p) for p in xy])
        np.testing.assert_allclose(lat, ref[:, 1], atol=5e-2)

    @pytest.mark.parametrize("name", ["straight", "circle_ccw", "circle_cw"])
    def test_position_and_heading(self, name):
        lane = LANES[name]
        path = Path.from_lanes([lane])
        s = np.linspace(0.0, lane.length, 37)
        expected = np.array([lane.position(x, 1.5) for x in s])
        # a segment's normal is off by up to step/(2R): 1.5 m · 1/60 + the chord's sagitta
        np.testing.assert_allclose(path.position(s, np.full_like(s, 1.5)), expected, atol=3e-2)
        ref_heading = np.array([lane.heading_at(x) for x in s[1:-1]])
        diff = np.angle(np.exp(1j * (path.heading(s[1:-1]) - ref_heading)))
        assert np.abs(diff).max() < 1.0 / RADIUS  # piecewise-constant heading of 1 m segments


class TestRoundTrip:
    @pytest.mark.parametrize("name", ["straight", "circle_ccw", "circle_cw"])
    def test_project_position(self, name):
        """Exact on the centreline; beside it, near a polyline vertex, a point may project onto
        the neighbouring segment: arc length then moves by at most |lat|·step/R."""
        path = Path.from_lanes([LANES[name]])
        rng = np.random.default_rng(1)
        s = rng.uniform(0.5, path.length - 0.5, 200)
        s2, lat2 = path.project(path.position(s, 0.0))
        np.testing.assert_allclose(s2, s, atol=1e-9)
        np.testing.assert_allclose(lat2, 0.0, atol=1e-9)
        lat = rng.uniform(-2.0, 2.0, 200)
        s2, lat2 = path.project(path.position(s, lat))
        assert (np.abs(s2 - s) <= np.abs(lat) * 1.0 / RADIUS + 1e-9).all()
        np.testing.assert_allclose(lat2, lat, atol=2e-3)

    def test_beyond_the_ends_is_linear(self):
        path = Path(np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]]))
        s, lat = path.project(np.array([[-5.0, 1.0], [27.0, -2.0]]))
        np.testing.assert_allclose(s, [-5.0, 27.0])
        np.testing.assert_allclose(lat, [1.0, -2.0])
        np.testing.assert_allclose(path.position(np.array([-5.0, 27.0]), np.array([1.0, -2.0])), [[-5.0, 1.0], [27.0, -2.0]])

    def test_reversed(self):
        path = Path.from_lanes([LANES["circle_ccw"]])
        back = path.reversed()
        xy = path.position(np.array([5.0, 20.0]), np.array([1.0, -1.0]))
        s, lat = path.project(xy)
        s_b, lat_b = back.project(xy)
        np.testing.assert_allclose(s_b, path.length - s, atol=1e-6)
        np.testing.assert_allclose(lat_b, -lat, atol=1e-6)

    def test_hint_window_picks_the_branch(self):
        """On a closed loop, a point at the seam projects to the start or the end by the hint."""
        loop = Path.from_lanes([CircularLane([0.0, 0.0], 20.0, 0.0, 2 * np.pi - 1e-3, clockwise=True)])
        xy = loop.position(0.3, 0.5)[None]
        s_end, _ = loop.project(xy, s_hint=loop.length - 1.0, window=10.0)
        s_start, _ = loop.project(xy, s_hint=1.0, window=10.0)
        assert s_start[0] == pytest.approx(0.3, abs=1e-2)
        assert s_end[0] > loop.length - 10.0

    def test_lanes_end_to_end(self):
        a = StraightLane([0.0, 0.0], [50.0, 0.0])
        b = CircularLane([50.0, 30.0], 30.0, -np.pi / 2.0, 0.0, clockwise=True)
        path = Path.from_lanes([a, b], lane_indices=[("a", "b", 0), ("b", "c", 0)])
        assert path.length == pytest.approx(a.length + b.length, abs=5e-3)
        assert path.lane_index_at(10.0) == ("a", "b", 0)
        assert path.lane_index_at(60.0) == ("b", "c", 0)
        assert (np.diff(path.s) > 0).all()  # no duplicated joint
        np.testing.assert_allclose(path.position(path.length), b.position(b.length, 0.0), atol=1e-6)


class TestSpeedLimits:
    @pytest.fixture
    def path(self):
        return Path(np.array([[0.0, 0.0], [200.0, 0.0]]), speed_limits=[(0.0, 10.0), (50.0, 20.0), (80.0, 5.0)])

    def test_zones(self, path):
        s = np.array([-3.0, 0.0, 49.9, 50.0, 79.0, 80.0, 250.0])
        np.testing.assert_array_equal(path.speed_limit(s), [10.0, 10.0, 10.0, 20.0, 20.0, 5.0, 5.0])
        assert float(path.speed_limit(60.0)) == 20.0

    def test_next_zone(self, path):
        assert path.next_speed_limit(10.0) == (20.0, 40.0)
        assert path.next_speed_limit(50.0) == (5.0, 30.0)
        limit, dist = path.next_speed_limit(100.0)
        assert limit == 5.0 and dist == np.inf

    def test_default_limit(self):
        assert float(Path(np.array([[0.0, 0.0], [1.0, 0.0]])).speed_limit(0.5)) == 20.0
