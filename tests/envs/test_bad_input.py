"""Bad input gives a clear error (or the documented clipping), never a crash inside highway-env."""

import gymnasium as gym
import numpy as np
import pytest
from env_helpers import make

from dell_rl.control import ACCELERATION_RANGE, STEERING_RANGE
from dell_rl.envs import EnvConfig, env_id


@pytest.fixture(scope="module")
def env():
    env = make("EmgBrake")
    env.reset(seed=0)
    return env


class TestActions:
    @pytest.mark.parametrize("action", [[np.nan, 0.0], [0.0, np.inf], [-np.inf, 0.0]])
    def test_non_finite_raises(self, env, action):
        env.reset(seed=0)
        with pytest.raises(ValueError, match="finite"):
            env.step(np.array(action, dtype=np.float32))

    @pytest.mark.parametrize("action", [[1.0], [1.0, 0.0, 0.0], 0.5, [[1.0, 0.0], [0.0, 0.0]], None])
    def test_wrong_shape_raises(self, env, action):
        env.reset(seed=0)
        with pytest.raises(ValueError, match="acceleration, steering"):
            env.step(action)

    def test_not_a_number_raises(self, env):
        env.reset(seed=0)
        with pytest.raises(ValueError):
            env.step(["fast", "left"])

    def test_out_of_range_is_clipped(self, env):
        """Documented: actions are clipped to the physical ranges, so commanding 100 m/s² gives
        at most 4 m/s² and a steering of 10 rad at most 0.7 rad."""
        env.reset(seed=0)
        ego = env.unwrapped.world.ego
        v0 = ego.speed
        env.step(np.array([100.0, 0.0], dtype=np.float32))
        assert ego.action["acceleration"] == ACCELERATION_RANGE[1] == 4.0
        dt = 1.0 / env.unwrapped.env_config.policy_frequency
        assert (ego.speed - v0) / dt <= 4.0 + 1e-6
        assert (ego.speed - v0) / dt > 3.9
        env.step(np.array([-100.0, 10.0], dtype=np.float32))
        assert ego.action["acceleration"] == ACCELERATION_RANGE[0]
        assert ego.action["steering"] == pytest.approx(STEERING_RANGE[1])

    def test_clipped_equals_bound(self):
        """A step with an out-of-range action is the step with the action at the bound."""
        a, b = make("Merge"), make("Merge")
        obs_a, _ = a.reset(seed=3)
        obs_b, _ = b.reset(seed=3)
        for _ in range(3):
            obs_a, *_ = a.step(np.array([50.0, -3.0], dtype=np.float32))
            obs_b, *_ = b.step(np.array([4.0, -0.7], dtype=np.float32))
        np.testing.assert_array_equal(obs_a["obs"]["ego"], obs_b["obs"]["ego"])

    def test_step_before_reset(self):
        with pytest.raises(RuntimeError, match="reset"):
            gym.make(env_id("TSign")).unwrapped.step(np.zeros(2, np.float32))
        # through gym.make, gymnasium's order enforcing answers first
        with pytest.raises(gym.error.ResetNeeded):
            gym.make(env_id("TSign")).step(np.zeros(2, np.float32))


class TestConfig:
    @pytest.mark.parametrize(
        "config, where, key, valid",
        [
            ({"polcy_frequency": 5}, "env config", "polcy_frequency", "policy_frequency"),
            ({"observation": {"bev_sise": 32}}, "env config observation", "bev_sise", "bev_size"),
            ({"confounders": {"noise": 0.1}}, "env config confounders", "noise", "bev_noise"),
            ({"scenario": {"road_lenght": [1, 2]}}, "EmgBrake scenario config", "road_lenght", "road_length"),
        ],
    )
    def test_unknown_key(self, config, where, key, valid):
        with pytest.raises(ValueError, match=f"unknown {where} key '{key}'; valid keys: .*{valid}"):
            make("EmgBrake", config)

    def test_scenario_keys_are_per_ability(self):
        make("Merge", {"scenario": {"traffic_headway": [1.5, 3.0]}}).close()
        with pytest.raises(ValueError, match="unknown TSign scenario config key 'traffic_headway'"):
            make("TSign", {"scenario": {"traffic_headway": [1.5, 3.0]}})

    @pytest.mark.parametrize(
        "config, match",
        [
            ({"policy_frequency": 0}, "policy_frequency must be a positive integer"),
            ({"simulation_frequency": 2.5}, "simulation_frequency must be a positive integer"),
            ({"simulation_frequency": 15}, "multiple of policy_frequency"),
            ({"observation": {"bev_size": 0}}, "bev_size must be a positive integer"),
            ({"observation": {"bev_resolution": -1.0}}, "bev_resolution must be > 0"),
            ({"confounders": {"bev_noise": -0.1}}, "bev_noise must be >= 0"),
            ({"confounders": {"object_dropout": 1.5}}, "object_dropout"),
            ({"confounders": {"bev_noise": "0.1"}}, "bev_noise must be a number"),
            ({"confounders": {"brake_cue": "yes"}}, "brake_cue must be true or false"),
            ({"confounders": {"brake_cue_threshold": 0.0}}, "brake_cue_threshold must be a deceleration > 0"),
            ({"confounders": {"brake_cue_rate": 1.5}}, r"brake_cue_rate must be a probability in \[0, 1\]"),
        ],
    )
    def test_bad_values(self, config, match):
        with pytest.raises(ValueError, match=match):
            EnvConfig.from_dict("EmgBrake", config)

    def test_not_a_dict(self):
        with pytest.raises(TypeError, match="observation must be a dict"):
            EnvConfig.from_dict("EmgBrake", {"observation": 32})

    def test_unknown_ability(self):
        with pytest.raises(ValueError, match="unknown ability 'Parking'"):
            EnvConfig.from_dict("Parking", {})
