"""NPC agents: the IDM law, following a stopped leader, brake events — on a real World."""

import numpy as np
import pytest

from dell_rl.envs.scenarios.roads import RoadBuilder
from dell_rl.world.agents import IDM, OBSTACLE, STALLED, Agent, idm_acceleration
from dell_rl.world.world import EgoPath, EgoVehicle, World, boxes_overlap


def small_world(length=400.0, limit=30.0):
    """Two straight lanes; the ego stands still at the start of the left one."""
    rng = np.random.default_rng(0)
    rb = RoadBuilder(rng)
    lanes = rb.straight_road("a", "b", (0.0, 0.0), length, 2, limit)
    road = rb.road()
    ego = EgoVehicle(road, lanes[1].position(5.0), 0.0, 0.0)
    road.vehicles.append(ego)
    world = World(road, ego, lanes[1], rb.surfaces, [EgoPath(p) for p in lanes], rng, time_limit=1e6)
    return world, lanes


def run(world, seconds):
    """Step with the ego standing; yield after each frame."""
    for _ in range(int(round(seconds / world.dt))):
        world.step(np.zeros(2))
        yield world


def gap(follower, leader):
    return leader.s - follower.s - (leader.LENGTH + follower.LENGTH) / 2.0


class TestIDM:
    def test_free_road_at_desired_speed_is_zero(self):
        assert idm_acceleration(IDM(), speed=10.0, desired=10.0) == pytest.approx(0.0, abs=1e-12)
        assert idm_acceleration(IDM(), speed=25.0, desired=25.0) == pytest.approx(0.0, abs=1e-12)

    def test_free_road(self):
        p = IDM()
        assert idm_acceleration(p, 0.0, 15.0) == pytest.approx(p.a_max)
        assert 0.0 < idm_acceleration(p, 10.0, 15.0) < p.a_max
        # above the desired speed it brakes, but no harder than the comfortable deceleration
        assert -p.b_comf <= idm_acceleration(p, 30.0, 15.0) < 0.0

    def test_leader(self):
        p = IDM()
        free = idm_acceleration(p, 15.0, 15.0)
        assert idm_acceleration(p, 15.0, 15.0, gap=100.0, lead_speed=15.0) < free
        assert idm_acceleration(p, 15.0, 15.0, gap=10.0, lead_speed=0.0) == -p.b_max  # bounded
        close = idm_acceleration(p, 10.0, 15.0, gap=20.0, lead_speed=5.0)
        far = idm_acceleration(p, 10.0, 15.0, gap=60.0, lead_speed=5.0)
        assert close < far
        # standing behind a standing leader at the minimum gap: no creeping forward
        assert idm_acceleration(p, 0.0, 15.0, gap=p.min_gap, lead_speed=0.0) <= 0.0


class TestFollowing:
    @pytest.mark.parametrize("kind", [STALLED, OBSTACLE])
    def test_stops_behind_standing_leader(self, kind):
        world, lanes = small_world()
        blocker = world.add_agent(Agent(world.road, lanes[0], 200.0, 0.0, kind=kind))
        car = world.add_agent(Agent(world.road, lanes[0], 20.0, 20.0, desired_speed=20.0))
        gaps = []
        for _ in run(world, 30.0):
            gaps.append(gap(car, blocker))
            assert not boxes_overlap(car.position, car.heading, car.LENGTH, car.WIDTH,
                                     blocker.position, blocker.heading, blocker.LENGTH, blocker.WIDTH)
        assert blocker.speed == 0.0 and blocker.s == 200.0  # static agents never move
        assert car.speed < 0.05
        assert 0.5 < gaps[-1] < 2.0 * IDM().min_gap
        assert min(gaps) > 0.0

    def test_follows_a_slower_leader(self):
        world, lanes = small_world(length=1000.0)
        lead = world.add_agent(Agent(world.road, lanes[0], 80.0, 10.0, desired_speed=10.0))
        car = world.add_agent(Agent(world.road, lanes[0], 20.0, 20.0, desired_speed=20.0))
        for _ in run(world, 40.0):
            assert gap(car, lead) > 0.0
        assert car.speed == pytest.approx(10.0, abs=0.5)
        assert gap(car, lead) == pytest.approx(IDM().min_gap + 10.0 * IDM().headway, rel=0.3)

    def test_stays_on_its_path(self):
        world, lanes = small_world()
        car = world.add_agent(Agent(world.road, lanes[0], 20.0, 15.0))
        for _ in run(world, 5.0):
            s, lat = lanes[0].project(car.position)
            assert abs(lat[0]) < 1e-9 and s[0] == pytest.approx(car.s)
        assert car.lane_index == lanes[0].lane_index_at(car.s)

    def test_respects_the_speed_limit(self):
        world, lanes = small_world(limit=12.0)
        car = world.add_agent(Agent(world.road, lanes[0], 20.0, 12.0, desired_speed=25.0))
        for _ in run(world, 10.0):
            pass
        assert car.speed <= 12.0 * 1.05 + 1e-6


class TestBrakeEvent:
    def test_stops_holds_and_resumes(self):
        world, lanes = small_world(length=600.0)
        t0, decel, hold = 1.0, 6.0, 2.0
        car = world.add_agent(Agent(world.road, lanes[0], 20.0, 18.0, desired_speed=18.0, brake_event=(t0, decel, hold)))
        speeds, times = [], []
        for w in run(world, 14.0):
            speeds.append(car.speed)
            times.append(w.time)
        speeds, times = np.array(speeds), np.array(times)
        assert speeds[times < t0 - 1e-9].min() == pytest.approx(18.0, abs=0.05)
        braking = (times > t0 + 0.15) & (speeds > 0.5)
        drops = -np.diff(speeds)[braking[1:]]
        assert drops.max() == pytest.approx(decel * world.dt, rel=0.05)
        stopped = times[speeds == 0.0]
        assert len(stopped)
        assert car.stopped_at is not None
        assert stopped.max() - stopped.min() == pytest.approx(hold, abs=0.3)
        assert speeds[-1] > 3.0  # drives on afterwards
        assert (speeds >= 0.0).all()

    def test_no_event_before_start(self):
        car_event = (5.0, 7.0, 1.0)
        world, lanes = small_world()
        car = world.add_agent(Agent(world.road, lanes[0], 20.0, 15.0, brake_event=car_event))
        assert car.brake_event_active(4.9) is None
        assert car.brake_event_active(5.0) == 7.0
