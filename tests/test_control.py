"""The waypoint controller: steering and speed laws, bounds, closed loop on highway-env's model."""

import numpy as np
import pytest
from highway_env.road.lane import CircularLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.kinematics import Vehicle

from dell_rl.control import ACCELERATION_RANGE, STEERING_RANGE, WHEELBASE, WaypointController
from dell_rl.data.keys import NUM_WAYPOINTS, WAYPOINT_SPACING

PATH_S = np.arange(1, NUM_WAYPOINTS + 1) * WAYPOINT_SPACING


def straight():
    return np.stack([PATH_S, np.zeros(NUM_WAYPOINTS)], axis=1)


def arc(radius, left=True):
    """Waypoints along a circle through the ego (ego frame, x forward, y left)."""
    s = PATH_S
    th = s / radius
    y = radius * (1.0 - np.cos(th))
    return np.stack([radius * np.sin(th), y if left else -y], axis=1)


class TestSteering:
    def test_straight_is_zero(self):
        ctrl = WaypointController()
        for v in (0.0, 5.0, 20.0):
            assert ctrl.steering(straight(), v) == pytest.approx(0.0, abs=1e-12)

    def test_left_curve_is_positive_right_negative(self):
        ctrl = WaypointController()
        assert ctrl.steering(arc(30.0, left=True), 10.0) > 0.0
        assert ctrl.steering(arc(30.0, left=False), 10.0) < 0.0
        assert ctrl.steering(arc(30.0, left=False), 10.0) == pytest.approx(-ctrl.steering(arc(30.0), 10.0))

    def test_curvature_inversion(self):
        """On a circle of radius R the pure-pursuit curvature is 1/R, inverted through the
        bicycle model: δ = atan(2·tan(asin(L/(2R)))). The look-ahead point is interpolated on
        the chords between waypoints, slightly inside the circle: a few percent on tight arcs."""
        ctrl = WaypointController()
        for radius, rel in ((20.0, 0.05), (50.0, 0.05), (200.0, 0.05)):
            expected = np.arctan(2.0 * np.tan(np.arcsin(WHEELBASE / (2.0 * radius))))
            assert ctrl.steering(arc(radius), 10.0) == pytest.approx(expected, rel=rel)
        # exact when a waypoint sits at the look-ahead distance (6 m at 10 m/s) on the arc
        radius = 30.0
        th = 6.0 / radius  # waypoint spacing small enough that the polyline length ≈ the arc
        pts = np.stack([radius * np.sin(th * np.arange(1, 11) / 10), radius * (1 - np.cos(th * np.arange(1, 11) / 10))], 1)
        expected = np.arctan(2.0 * np.tan(np.arcsin(WHEELBASE / (2.0 * radius))))
        assert ctrl.steering(pts, 10.0) == pytest.approx(expected, rel=1e-3)

    def test_tighter_curve_steers_more(self):
        ctrl = WaypointController()
        assert ctrl.steering(arc(15.0), 10.0) > ctrl.steering(arc(40.0), 10.0) > 0.0

    def test_collapsed_plan_gives_no_direction(self):
        assert WaypointController().steering(np.zeros((NUM_WAYPOINTS, 2)), 0.0) == 0.0

    def test_short_plan_extended(self):
        """A plan shorter than the look-ahead (slow) still steers towards its direction."""
        pts = np.stack([np.linspace(0.1, 1.0, NUM_WAYPOINTS), np.linspace(0.05, 0.5, NUM_WAYPOINTS)], 1)
        assert WaypointController().steering(pts, 0.5) > 0.0


class TestSpeed:
    def test_proportional(self):
        ctrl = WaypointController(speed_gain=2.0)
        assert ctrl.acceleration(12.0, 10.0) == pytest.approx(4.0)
        assert ctrl.acceleration(10.0, 10.0) == 0.0
        assert ctrl.acceleration(9.0, 10.0) == pytest.approx(-2.0)

    def test_standstill_target_brakes(self):
        ctrl = WaypointController()
        assert ctrl.acceleration(0.0, 10.0) < 0.0
        assert ctrl.acceleration(0.0, 1.0) <= -2.0  # holds firmly near standstill
        assert ctrl.acceleration(0.0, 0.0) <= -2.0  # and at standstill does not creep
        action = ctrl(np.zeros((NUM_WAYPOINTS, 2)), target_speed=0.0, speed=0.0)
        assert action[0] < 0.0 and action[1] == 0.0

    def test_bounds(self):
        ctrl = WaypointController()
        assert ctrl.acceleration(100.0, 0.0) == ACCELERATION_RANGE[1]
        assert ctrl.acceleration(0.0, 40.0) == ACCELERATION_RANGE[0]
        sharp = np.stack([np.ones(NUM_WAYPOINTS), np.arange(1, NUM_WAYPOINTS + 1) * 3.0], 1)
        for pts in (sharp, sharp * [1, -1]):
            steer = ctrl.steering(pts, 10.0)
            assert STEERING_RANGE[0] <= steer <= STEERING_RANGE[1]
            assert abs(steer) == pytest.approx(STEERING_RANGE[1])
        action = ctrl(sharp, 1e3, 0.0)
        assert action.dtype == np.float32 and action.shape == (2,)

    def test_many_random_plans_in_bounds(self):
        ctrl = WaypointController()
        rng = np.random.default_rng(0)
        for _ in range(200):
            pts = rng.normal(0.0, 20.0, (NUM_WAYPOINTS, 2))
            acc, steer = ctrl(pts, rng.uniform(0, 30), rng.uniform(0, 30))
            assert ACCELERATION_RANGE[0] <= acc <= ACCELERATION_RANGE[1]
            assert STEERING_RANGE[0] <= steer <= STEERING_RANGE[1]
            assert np.isfinite([acc, steer]).all()


class TestClosedLoop:
    @pytest.mark.parametrize("clockwise", [True, False])
    def test_tracks_a_circle_of_radius_30(self, clockwise):
        """highway-env's bicycle model following waypoints on a 30 m circle at 10 m/s, 10 Hz:
        the cross-track error stays below 0.5 m and the speed converges."""
        radius, v_ref, dt = 30.0, 10.0, 0.1
        lane = CircularLane([0.0, 0.0], radius, 0.0, 4 * np.pi, clockwise=clockwise)
        network = RoadNetwork()
        network.add_lane("a", "b", lane)
        road = Road(network, np_random=None, record_history=False)
        vehicle = Vehicle(road, lane.position(0.0, 0.0), lane.heading_at(0.0), 8.0)
        ctrl = WaypointController()
        errors, travelled = [], 0.0
        for _ in range(int(20.0 / dt)):
            s, lat = lane.local_coordinates(vehicle.position)
            errors.append(abs(lat))
            ahead = s + PATH_S
            world = np.array([lane.position(x, 0.0) for x in ahead])
            d = world - vehicle.position
            c, sn = np.cos(vehicle.heading), np.sin(vehicle.heading)
            local = np.stack([c * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + c * d[:, 1]], 1)
            acc, steer = ctrl(local, v_ref, vehicle.speed)
            vehicle.act({"acceleration": float(acc), "steering": float(steer)})
            vehicle.step(dt)
            travelled += vehicle.speed * dt
        assert max(errors) < 0.5
        assert vehicle.speed == pytest.approx(v_ref, abs=0.1)
        assert travelled > 2 * np.pi * radius  # more than once round
