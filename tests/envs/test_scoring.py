"""Driving score arithmetic and the infraction monitor in closed loop on real episodes."""

import numpy as np
import pytest
from env_helpers import expert_action, make

from dell_rl.envs import PENALTIES, driving_score

END_KEYS = {"route_completion", "driving_score", "success", "infraction_counts"}


def naive(obs):
    """Expert steering, always accelerate 2 m/s², never brake."""
    return np.array([2.0, obs["expert"]["action"][1]], dtype=np.float32)


def episode(ability, seed, policy, max_steps=2000):
    """(infractions of every step, last info, rewards, terminated, truncated)."""
    env = make(ability)
    obs, info = env.reset(seed=seed)
    assert info == {"infractions": []}
    found, rewards = [], []
    for _ in range(max_steps):
        obs, reward, terminated, truncated, info = env.step(policy(obs))
        found += info["infractions"]
        rewards.append(reward)
        if terminated or truncated:
            return found, info, rewards, terminated, truncated, env.unwrapped
        assert not END_KEYS & info.keys(), "end-of-episode keys before the end"
    raise AssertionError("episode did not end")


class TestDrivingScore:
    def test_penalties_are_bench2drive(self):
        expected = {"collision_vehicle": 0.60, "collision_static": 0.65, "red_light": 0.70,
                    "stop_sign": 0.80, "fail_to_yield": 0.70, "timeout": 0.70}
        for name, p in expected.items():
            assert PENALTIES[name] == p

    def test_arithmetic(self):
        assert driving_score(100.0, {}) == 100.0
        assert driving_score(50.0, {}) == 50.0
        assert driving_score(100.0, {"collision_vehicle": 1}) == pytest.approx(60.0)
        assert driving_score(100.0, {"collision_vehicle": 2}) == pytest.approx(36.0)
        assert driving_score(80.0, {"red_light": 1, "stop_sign": 1}) == pytest.approx(80 * 0.7 * 0.8)
        assert driving_score(90.0, {"timeout": 1, "fail_to_yield": 0}) == pytest.approx(63.0)
        assert driving_score(100.0, {"off_road": 1}) == 100.0  # priced in route completion

    def test_unknown_infraction_raises(self):
        with pytest.raises(KeyError, match="unknown infraction 'crash'") as err:
            driving_score(100.0, {"crash": 1})
        assert "collision_vehicle" in str(err.value)


class TestClosedLoop:
    @pytest.mark.parametrize(
        "ability, seed, infraction",
        [("EmgBrake", 0, "collision_static"), ("EmgBrake", 1, "collision_vehicle"),
         ("TSign", 0, "stop_sign"), ("TSign", 1, "red_light")],
    )
    def test_naive_gets_infractions_expert_none(self, ability, seed, infraction):
        found, info, _, _, _, _ = episode(ability, seed, naive)
        assert infraction in found
        assert set(found) <= {"collision_static", "collision_vehicle", "speeding", "red_light", "stop_sign"}
        assert not info["success"]
        assert info["infraction_counts"][infraction] >= 1
        assert info["driving_score"] < 100.0

        found, info, _, terminated, _, _ = episode(ability, seed, expert_action)
        assert found == []
        assert terminated and info["success"]
        assert info["route_completion"] == 100.0 and info["driving_score"] == 100.0

    def test_collision_ends_the_episode(self):
        found, info, _, terminated, truncated, _ = episode("EmgBrake", 1, naive)
        assert terminated and not truncated
        assert found[-1] == "collision_vehicle"
        assert info["route_completion"] < 100.0
        assert info["driving_score"] == pytest.approx(
            driving_score(info["route_completion"], info["infraction_counts"]))

    def test_end_info(self, ability):
        _, info, _, _, _, _ = episode(ability, 1, expert_action)
        assert END_KEYS <= info.keys()
        assert 0.0 <= info["route_completion"] <= 100.0
        assert info["driving_score"] == pytest.approx(
            driving_score(info["route_completion"], info["infraction_counts"]))
        assert info["success"] == (info["route_completion"] == 100.0 and not info["infraction_counts"])

    def test_reward_tracks_progress(self):
        """The episode's reward sums to the route progress minus ``1 - penalty`` per infraction."""
        env = make("TSign")
        obs, _ = env.reset(seed=1)
        world = env.unwrapped.world
        s0 = world.max_route_s
        total, found = 0.0, []
        while True:
            obs, reward, terminated, truncated, info = env.step(naive(obs))
            total += reward
            found += info["infractions"]
            if terminated or truncated:
                break
        assert found
        penalties = sum(1.0 - PENALTIES[name] for name in found)
        progress = (world.max_route_s - s0) / world.route.length
        assert total == pytest.approx(progress - penalties, abs=1e-9)

    def test_leaving_the_road(self):
        found, info, _, terminated, _, _ = episode("Overtake", 0, lambda obs: np.array([1.0, 0.3], np.float32), max_steps=200)
        assert terminated
        assert found[-1] in ("off_road", "collision_vehicle", "collision_static")
        assert not info["success"]

    def test_timeout(self):
        found, info, _, terminated, truncated, env = episode(
            "Merge", 0, lambda obs: np.array([-8.0, 0.0], np.float32))
        assert truncated and not terminated
        assert found[-1] == "timeout" and info["infraction_counts"]["timeout"] == 1
        assert env.world.time == pytest.approx(env.world.time_limit, abs=0.11)
        assert info["driving_score"] == pytest.approx(info["route_completion"] * 0.7)
