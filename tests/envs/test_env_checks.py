"""gymnasium's ``check_env`` and torchrl's ``check_env_specs`` pass for every ability."""

import warnings

import numpy as np
from env_helpers import make
from gymnasium.utils.env_checker import check_env
from torchrl.envs import GymEnv, GymWrapper
from torchrl.envs.utils import check_env_specs

from dell_rl.data import keys
from dell_rl.envs import env_id


class TestGymnasium:
    def test_check_env(self, ability):
        env = make(ability)
        with warnings.catch_warnings():
            # infinite bounds of positions/velocities and the asymmetric physical action range
            # are deliberate; check_env only advises against them
            warnings.filterwarnings("ignore", message=".*(infinity|symmetric and normalized).*")
            check_env(env.unwrapped, skip_render_check=True)

    def test_observations_stay_in_space(self, ability):
        env = make(ability)
        obs, _ = env.reset(seed=5)
        assert env.observation_space.contains(obs)
        for _ in range(15):
            obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            assert env.observation_space.contains(obs)
            assert np.isfinite(reward)
            if terminated or truncated:
                break

    def test_space_layout(self, ability):
        space = make(ability).observation_space
        spec = keys.ObservationSpec()
        for (group, name), shape in spec.shapes().items():
            assert space[group][name].shape == shape
            assert space[group][name].dtype == spec.dtypes()[(group, name)]


class TestTorchRL:
    def test_check_env_specs_gym_wrapper(self, ability):
        check_env_specs(GymWrapper(make(ability)), seed=0)

    def test_check_env_specs_gym_env(self, ability):
        env = GymEnv(env_id(ability))
        check_env_specs(env, seed=1)
        td = env.reset()
        assert td["obs", "bev"].shape == keys.ObservationSpec().shapes()[keys.OBS_BEV]
        assert td["expert", "waypoints"].shape == (keys.NUM_WAYPOINTS, 2)
