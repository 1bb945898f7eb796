"""The privileged expert: plan format, closed-loop success, statelessness, recovery."""

import copy

import gymnasium as gym
import numpy as np
import pytest

import dell_rl  # noqa: F401  (registers the envs)
from dell_rl.control import ACCELERATION_RANGE, STEERING_RANGE
from dell_rl.data import keys
from dell_rl.envs import env_id
from dell_rl.expert import ExpertPlan, ExpertPlanner
from dell_rl.world.regulations import STOP_SIGN, STOP_ZONE

SEEDS = (0, 1, 2)


def world_state(world) -> dict:
    """Everything of a world that stepping (or a planner with side effects) could change."""
    ego = world.ego
    return {
        "time": world.time,
        "route_s": world.route_s,
        "max_route_s": world.max_route_s,
        "served": sorted(world.served_stops),
        "ego": (ego.position.copy(), ego.heading, ego.speed, dict(ego.action)),
        "agents": [
            (id(a), a.position.copy(), a.heading, a.speed, a.s, a.acceleration, a.leader_is_ego,
             a.stopped_at, sorted(a.served_stops))
            for a in world.agents
        ],
        "flows": [f.next_entry for f in world.flows],
        "rng": copy.deepcopy(world.rng.bit_generator.state),
        "vehicles": [id(v) for v in world.road.vehicles],
    }


def assert_same_state(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if key == "ego":
            np.testing.assert_array_equal(a[key][0], b[key][0])
            assert a[key][1:] == b[key][1:]
        elif key == "agents":
            assert len(a[key]) == len(b[key])
            for x, y in zip(a[key], b[key], strict=True):
                np.testing.assert_array_equal(x[1], y[1])
                assert x[:1] + x[2:] == y[:1] + y[2:]
        else:
            assert a[key] == b[key], key


def drive(ability, seed, policy=None, max_steps=2000):
    """Run an episode; ``policy(obs, step)`` or the expert. Returns the last info and the env."""
    env = gym.make(env_id(ability))
    obs, _ = env.reset(seed=seed)
    for step in range(max_steps):
        action = obs["expert"]["action"] if policy is None else policy(obs, step)
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return info, env
    raise AssertionError("episode did not end")


class TestPlan:
    def test_shapes_and_dtypes(self, ability):
        env = gym.make(env_id(ability))
        env.reset(seed=0)
        plan = env.unwrapped.expert.plan(env.unwrapped.world)
        assert isinstance(plan, ExpertPlan)
        assert plan.waypoints.shape == (keys.NUM_WAYPOINTS, 2) and plan.waypoints.dtype == np.float32
        assert plan.action.shape == (2,) and plan.action.dtype == np.float32
        assert isinstance(plan.target_speed, float) and plan.target_speed >= 0.0
        # the target speed is the one the controller turns back into the plan's acceleration
        speed = env.unwrapped.world.ego.speed
        ctrl = env.unwrapped.expert.controller
        assert ctrl.acceleration(plan.target_speed, speed) == pytest.approx(float(plan.action[0]), abs=1e-5)
        assert 0 <= plan.lane < len(env.unwrapped.world.ego_paths)
        assert ACCELERATION_RANGE[0] <= plan.action[0] <= ACCELERATION_RANGE[1]
        assert STEERING_RANGE[0] <= plan.action[1] <= STEERING_RANGE[1]

    def test_labels_in_observation(self):
        """The env's expert labels are the plan of the state it returns."""
        env = gym.make(env_id("Merge"))
        obs, _ = env.reset(seed=1)
        for _ in range(5):
            obs, *_ = env.step(obs["expert"]["action"])
            plan = ExpertPlanner().plan(env.unwrapped.world)
            np.testing.assert_array_equal(obs["expert"]["waypoints"], plan.waypoints)
            np.testing.assert_array_equal(obs["expert"]["action"], plan.action)
            assert obs["expert"]["target_speed"].dtype == np.float32
            assert float(obs["expert"]["target_speed"]) == pytest.approx(plan.target_speed, rel=1e-6)

    def test_waypoints_are_the_path_spaced_along_it(self):
        """On a free straight road the waypoints run straight ahead, ``WAYPOINT_SPACING`` apart,
        whatever the speed; standing still, the path still points the way (a learner can start)."""
        env = gym.make(env_id("EmgBrake"))
        obs, _ = env.reset(seed=2)
        wp = obs["expert"]["waypoints"]
        steps = np.linalg.norm(np.diff(np.concatenate([np.zeros((1, 2)), wp]), axis=0), axis=1)
        np.testing.assert_allclose(steps, keys.WAYPOINT_SPACING, atol=0.05)
        assert np.abs(wp[:, 1]).max() < 0.3
        world = env.unwrapped.world
        world.ego.speed = 0.0
        still = env.unwrapped.expert.plan(world).waypoints
        np.testing.assert_allclose(still, wp, atol=0.05)


class TestClosedLoop:
    @pytest.mark.parametrize("seed", SEEDS)
    def test_expert_succeeds(self, ability, seed):
        info, _ = drive(ability, seed)
        assert info["success"], info
        assert info["route_completion"] == 100.0 and info["driving_score"] == 100.0


class TestStateless:
    @pytest.mark.parametrize("steps", [0, 25])
    def test_plan_twice_identical_and_world_unchanged(self, ability, steps):
        env = gym.make(env_id(ability))
        obs, _ = env.reset(seed=1)
        for _ in range(steps):
            obs, *_ = env.step(obs["expert"]["action"])
        world = env.unwrapped.world
        before = world_state(world)
        planner = ExpertPlanner(perception=env.unwrapped.expert.perception)
        a, b = planner.plan(world), planner.plan(world)
        assert_same_state(before, world_state(world))
        for field in ("waypoints", "action"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
        assert (a.target_speed, a.lane) == (b.target_speed, b.lane)
        # a fresh planner and the env's own give the same plan: nothing is remembered
        c = env.unwrapped.expert.plan(world)
        np.testing.assert_array_equal(a.waypoints, c.waypoints)
        np.testing.assert_array_equal(a.action, c.action)

    def test_planning_does_not_change_the_episode(self):
        """Extra plan() calls between steps leave the episode exactly as it was."""
        def run(extra_plans):
            env = gym.make(env_id("Overtake"))
            obs, _ = env.reset(seed=2)
            out = []
            for _ in range(15):
                for _ in range(extra_plans):
                    env.unwrapped.expert.plan(env.unwrapped.world)
                obs, *_ = env.step(obs["expert"]["action"])
                out.append(np.concatenate([obs["obs"]["ego"], obs["expert"]["waypoints"].ravel()]))
            return np.stack(out)

        np.testing.assert_array_equal(run(0), run(3))


class TestRecovery:
    def test_labels_finite_and_recovers_from_learner_states(self):
        """After 20 steps of a wobbly learner (expert action + steering noise) the expert's
        labels stay finite and it completes the route from there on some EmgBrake seed."""
        outcomes = []
        for seed in SEEDS:
            rng = np.random.default_rng(seed)
            env = gym.make(env_id("EmgBrake"))
            obs, _ = env.reset(seed=seed)
            lateral = []
            info = {}
            for step in range(2000):
                for key in ("waypoints", "action"):
                    assert np.isfinite(obs["expert"][key]).all()
                action = obs["expert"]["action"].copy()
                if step < 20:
                    action[1] += rng.normal(0.0, 0.15)
                    world = env.unwrapped.world
                    lateral.append(abs(float(world.route.project(world.ego.position)[1][0])))
                obs, _, terminated, truncated, info = env.step(action)
                if terminated or truncated:
                    break
            assert max(lateral) > 0.3, "the wobble did not move the ego off its lane centre"
            outcomes.append(info.get("route_completion") == 100.0 and not info["infraction_counts"])
        assert any(outcomes), outcomes


class TestPerception:
    def test_the_env_expert_perceives_what_the_observation_lists(self):
        env = gym.make(env_id("EmgBrake"))
        env.reset(seed=0)
        spec = env.unwrapped.env_config.observation
        assert env.unwrapped.expert.perception == (spec.object_range, spec.max_objects)

    def test_an_obstacle_beyond_the_range_is_ignored_until_it_is_seen(self):
        """A road-works obstacle ahead of an ego at 22 m/s: the all-seeing planner starts to
        brake for it while it is more than 100 m away; the perceiving one (100 m, the
        observation's range) keeps its speed until the obstacle is within range."""
        env = gym.make(env_id("EmgBrake"), config={"scenario": {"blocked_probability": 1.0,
                                                                "obstacle_distance": [170.0, 170.0],
                                                                "ego_speed": [22.0, 22.0]}})
        obs, _ = env.reset(seed=3)
        (obstacle,) = [a for a in env.unwrapped.world.agents if a.static]
        seeing, blind = ExpertPlanner(), ExpertPlanner(perception=(100.0, 16))
        first_brake = None
        for _ in range(100):
            world = env.unwrapped.world
            dist = float(np.linalg.norm(obstacle.position - world.ego.position))
            if first_brake is None and seeing.plan(world).action[0] < -0.5:
                first_brake = dist
                assert blind.plan(world).action[0] > -0.5
            if dist < 95.0:
                assert blind.plan(world).action[0] < -0.5
                break
            obs, *_ = env.step(seeing.plan(world).action)
        assert first_brake is not None and first_brake > 100.0


class TestLaneView:
    def test_gaps_are_bumper_to_bumper_with_the_ego_length(self):
        """The leader's gap subtracts half of its and of the ego's own length (not a fixed
        5 m): an ego 3 m longer sees the same leader 1.5 m closer."""
        env = gym.make(env_id("EmgBrake"), config={"scenario": {"blocked_probability": 1.0,
                                                                "obstacle_distance": [60.0, 60.0]}})
        env.reset(seed=3)
        world, planner = env.unwrapped.world, ExpertPlanner()

        def own_lane():
            return min(planner._lanes(world), key=lambda ln: abs(ln.lat_ego))

        lane = own_lane()
        leader = lane.leader()
        k = leader.index
        assert leader.gap == lane.s[k] - lane.s_ego - (world.agents[k].LENGTH + world.ego.LENGTH) / 2.0
        assert leader.speed == lane.along[k]
        world.ego.LENGTH += 3.0
        longer = own_lane().leader()
        assert longer.index == k and longer.gap == pytest.approx(leader.gap - 1.5)


def test_a_standing_ego_creeps_to_a_wait_point_ahead():
    """The wait before a conflict past the give-way line has onset 0 (brake from now on): an ego
    already standing short of it must still roll up to it (it was held still where it stood, and
    a learner that stopped 2 m past the line waited there for the rest of the route)."""
    planner = ExpertPlanner()
    assert planner._stop_at(0.0, 8.0, onset=0.0) == np.inf  # free: the IDM moves it off
    assert planner._stop_at(3.0, 8.0, onset=0.0) < 0.0  # moving: brakes to stop at the point
    assert planner._stop_at(0.0, planner.stop_margin - 0.1, onset=0.0) < 0.0  # at it: stays


@pytest.mark.parametrize("ability", ["EmgBrake", "Merge", "Overtake", "GiveWay"])
def test_line_setback_leaves_the_abilities_without_stop_lines_alone(ability):
    """Only TSign has stop-sign and traffic-light lines, so a config with the setback labels
    every other ability exactly as one without it (the cpu config's storages of those abilities
    stay valid): the same expert labels, step for step."""
    runs = []
    for env_config in ({}, {"expert": {"line_setback": 2.0}}):
        env = gym.make(env_id(ability), config=env_config)
        obs, _ = env.reset(seed=3)
        labels = []
        for _ in range(80):
            labels.append((obs["expert"]["waypoints"].copy(), float(obs["expert"]["target_speed"])))
            obs, _, terminated, truncated, _ = env.step(obs["expert"]["action"])
            if terminated or truncated:
                break
        runs.append(labels)
    plain, back = runs
    assert len(plain) == len(back)
    for (wp_a, v_a), (wp_b, v_b) in zip(plain, back, strict=True):
        np.testing.assert_array_equal(wp_a, wp_b)
        assert v_a == v_b


def _stop_sign_stands(env_config, seeds=range(4)):
    """Distance (m) from the ego's front to each stop-sign line where the expert's stop counted."""
    env = gym.make(env_id("TSign"), config=env_config)
    stands = []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        world = env.unwrapped.world
        for _ in range(2000):
            served = set(world.served_stops)
            obs, _, terminated, truncated, info = env.step(obs["expert"]["action"])
            front = world.route_s + world.ego.LENGTH / 2.0
            stands += [ln.s - front for ln in world.stop_lines
                       if ln.kind == STOP_SIGN and ln.index in world.served_stops - served]
            if terminated or truncated:
                break
        assert info["success"], info
    assert stands, "no stop-sign route among the TSign seeds"
    return stands


def test_line_setback_stands_the_expert_further_short_of_a_stop_sign_line():
    """By default the expert stands ``stop_margin`` (1 m) before a stop-sign line; the env
    config ``expert: {line_setback: 2.0}`` makes it 3 m, still inside the 6 m zone where the
    stop counts (room for a learner that brakes a little late: on TSign it crossed at 1.5 m/s
    where the expert stood 1 m short). Settings the planner has not, or beyond the zone, are
    refused."""
    plain = _stop_sign_stands({})
    assert 0.5 <= min(plain) and max(plain) <= 1.5
    back = _stop_sign_stands({"expert": {"line_setback": 2.0}})
    assert 2.5 <= min(back) and max(back) <= 3.5
    with pytest.raises(ValueError, match="stop zone"):
        ExpertPlanner(line_setback=STOP_ZONE)
    with pytest.raises(ValueError, match="unknown env config expert setting"):
        gym.make(env_id("TSign"), config={"expert": {"line_sidestep": 2.0}})
    with pytest.raises(ValueError, match="must be a number"):
        gym.make(env_id("TSign"), config={"expert": {"line_setback": "far"}})
