"""The five ability ids are registered on ``import dell_rl``; unknown abilities are refused."""

import subprocess
import sys

import gymnasium as gym
import pytest

from dell_rl.data.keys import ABILITIES
from dell_rl.envs import DrivingEnv, env_id

IDS = ["dell/EmgBrake-v0", "dell/TSign-v0", "dell/Merge-v0", "dell/Overtake-v0", "dell/GiveWay-v0"]


class TestRegistration:
    def test_ids(self):
        assert [env_id(a) for a in ABILITIES] == IDS

    def test_registered_on_import(self):
        code = (
            "import gymnasium as gym; import dell_rl; "
            f"missing = [i for i in {IDS!r} if i not in gym.registry]; "
            "assert not missing, missing"
        )
        subprocess.run([sys.executable, "-c", code], check=True)

    @pytest.mark.parametrize("ability", ABILITIES)
    def test_make_gives_the_ability_env(self, ability):
        env = gym.make(env_id(ability))
        assert isinstance(env.unwrapped, DrivingEnv)
        assert env.unwrapped.ability == ability
        env.close()

    def test_register_all_is_idempotent(self):
        from dell_rl.envs import register_all

        register_all()
        assert all(i in gym.registry for i in IDS)


class TestUnknownAbility:
    @pytest.mark.parametrize("name", ["Merging", "merge", "", "Highway"])
    def test_env_id_raises_listing_valid(self, name):
        with pytest.raises(ValueError, match="unknown ability") as err:
            env_id(name)
        for ability in ABILITIES:
            assert ability in str(err.value)
