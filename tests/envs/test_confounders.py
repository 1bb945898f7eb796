"""Sensor confounders: off by default, seeded per episode, never touching labels."""

import numpy as np
import pytest
from env_helpers import LABEL_KEYS, assert_frames_equal, make, rollout

from dell_rl.data import keys
from dell_rl.envs.config import Confounders
from dell_rl.envs.confounders import BRAKE_CUE_PIXELS, ConfounderSampler

ALL = {"bev_noise": 0.1, "object_noise": 0.5, "object_dropout": 0.3, "position_jitter": 1.0}
OBS_KEYS = [keys.OBS_BEV, keys.OBS_OBJECTS, keys.OBS_EGO]
STEPS = 12


def run(ability, seed, confounders=None, steps=STEPS):
    config = None if confounders is None else {"confounders": confounders}
    return rollout(make(ability, config), seed=seed, steps=steps)[0]


class TestOffByDefault:
    def test_default_equals_empty_and_zero(self, ability):
        default = run(ability, 3)
        for confounders in ({}, dict.fromkeys(ALL, 0.0)):
            for a, b in zip(default, run(ability, 3, confounders), strict=True):
                assert_frames_equal(a, b)

    def test_default_config_inactive(self):
        assert not Confounders().active
        assert Confounders(object_dropout=0.1).active


class TestEnabled:
    def test_obs_differ_labels_identical(self, ability):
        clean = run(ability, 5)
        noisy = run(ability, 5, ALL)
        assert len(clean) == len(noisy)
        for a, b in zip(clean, noisy, strict=True):
            assert_frames_equal(a, b, only=LABEL_KEYS)
            np.testing.assert_array_equal(a[keys.OBS_EGO], b[keys.OBS_EGO])
        assert any(not np.array_equal(a[keys.OBS_BEV], b[keys.OBS_BEV]) for a, b in zip(clean, noisy, strict=True))

    def test_same_seed_same_noise(self, ability):
        a_frames, b_frames = run(ability, 8, ALL), run(ability, 8, ALL)
        for a, b in zip(a_frames, b_frames, strict=True):
            assert_frames_equal(a, b)

    def test_noise_is_per_episode(self):
        """Two episodes of one env with the same seed get the same noise; other seeds other noise."""
        env = make("Merge", {"confounders": {"bev_noise": 0.2}})
        first, _ = rollout(env, seed=1, steps=2)
        rollout(env, seed=2, steps=2)
        again, _ = rollout(env, seed=1, steps=2)
        for a, b in zip(first, again, strict=True):
            assert_frames_equal(a, b)

    def test_in_observation_space(self):
        env = make("EmgBrake", {"confounders": ALL})
        obs, _ = env.reset(seed=0)
        for _ in range(5):
            assert env.observation_space.contains(obs)
            obs, *_ = env.step(obs["expert"]["action"])


class TestEach:
    def test_bev_noise_only_bev(self):
        clean, noisy = run("EmgBrake", 2, steps=3), run("EmgBrake", 2, {"bev_noise": 0.05}, steps=3)
        for a, b in zip(clean, noisy, strict=True):
            assert not np.array_equal(a[keys.OBS_BEV], b[keys.OBS_BEV])
            assert b[keys.OBS_BEV].dtype == np.uint8
            diff = a[keys.OBS_BEV].astype(np.float64) - b[keys.OBS_BEV].astype(np.float64)
            assert np.abs(diff / keys.BEV_SCALE).mean() < 0.05
            np.testing.assert_array_equal(a[keys.OBS_OBJECTS], b[keys.OBS_OBJECTS])

    def test_object_noise_keeps_rows(self):
        clean, noisy = run("EmgBrake", 2, steps=5), run("EmgBrake", 2, {"object_noise": 0.3}, steps=5)
        changed = 0
        for a, b in zip(clean, noisy, strict=True):
            oa, ob = a[keys.OBS_OBJECTS], b[keys.OBS_OBJECTS]
            np.testing.assert_array_equal(oa[:, 0], ob[:, 0])
            np.testing.assert_array_equal(oa[:, 7:], ob[:, 7:])  # size and static untouched
            np.testing.assert_array_equal(oa[oa[:, 0] == 0], ob[oa[:, 0] == 0])  # empty rows stay empty
            np.testing.assert_array_equal(a[keys.OBS_BEV], b[keys.OBS_BEV])
            changed += int((oa[:, 1:3] != ob[:, 1:3]).any(axis=1).sum())
        assert changed > 0

    def test_object_dropout(self):
        clean, noisy = run("EmgBrake", 2, steps=10), run("EmgBrake", 2, {"object_dropout": 0.5}, steps=10)
        dropped = 0
        for a, b in zip(clean, noisy, strict=True):
            pa, pb = a[keys.OBS_OBJECTS][:, 0] > 0, b[keys.OBS_OBJECTS][:, 0] > 0
            assert not (pb & ~pa).any()
            np.testing.assert_array_equal(b[keys.OBS_OBJECTS][pb], a[keys.OBS_OBJECTS][pb])
            assert (b[keys.OBS_OBJECTS][pa & ~pb] == 0).all()
            np.testing.assert_array_equal(b[keys.AUX_BOXES_MASK], pa)  # the label keeps them
            dropped += int((pa & ~pb).sum())
        assert dropped > 0

    def test_position_jitter_moves_bev_and_objects_alike(self):
        """With a jittered frame the objects still sit on lit pixels of the jittered BEV."""
        spec = keys.ObservationSpec()
        vehicles = keys.BEV_CHANNELS.index("vehicles")
        env = make("EmgBrake", {"confounders": {"position_jitter": 3.0}})
        frames, _ = rollout(env, seed=2, steps=20)
        offset = env.unwrapped.confounders.offset
        assert np.abs(offset).max() >= 1.0, "pick a seed with a visible offset"
        seen = 0
        for f in frames:
            objects = f[keys.OBS_OBJECTS][f[keys.OBS_OBJECTS][:, 0] > 0]
            n, r = spec.bev_size, spec.bev_resolution
            row = np.floor((n * r - spec.bev_behind - objects[:, 1]) / r).astype(int)
            col = np.floor((n * r / 2.0 - objects[:, 2]) / r).astype(int)
            inside = (row >= 1) & (row < n - 1) & (col >= 1) & (col < n - 1)
            assert (f[keys.OBS_BEV][vehicles, row[inside], col[inside]] == keys.BEV_SCALE).all()
            seen += int(inside.sum())
        assert seen > 0


STOP = keys.BEV_CHANNELS.index("stop")
CUE = (STOP, slice(0, BRAKE_CUE_PIXELS), slice(0, BRAKE_CUE_PIXELS))


def cue_lit(frame) -> bool:
    square = frame[keys.OBS_BEV][CUE]
    assert square.min() == square.max(), "the cue square is lit whole or not at all"
    return bool(square.max() == keys.BEV_SCALE)


class TestBrakeCue:
    """The spurious cue: the expert's braking where the env labels, a coin where it does not."""

    def test_lit_exactly_when_the_expert_brakes(self):
        clean = run("EmgBrake", 0, steps=200)
        cued = run("EmgBrake", 0, {"brake_cue": True}, steps=200)
        assert len(clean) == len(cued)
        lit = []
        for a, b in zip(clean, cued, strict=True):
            assert_frames_equal(a, b, only=LABEL_KEYS + [keys.OBS_OBJECTS, keys.OBS_EGO])
            outside = b[keys.OBS_BEV].copy()
            outside[CUE] = a[keys.OBS_BEV][CUE]
            np.testing.assert_array_equal(outside, a[keys.OBS_BEV])  # nothing but the square changes
            assert cue_lit(b) == (float(b[keys.EXPERT_ACTION][0]) < -1.0)
            lit.append(cue_lit(b))
        assert 0 < sum(lit) < len(lit), "pick a route on which the expert brakes some of the time"

    def test_threshold(self):
        frames = run("EmgBrake", 0, {"brake_cue": True, "brake_cue_threshold": 3.0}, steps=200)
        assert [cue_lit(f) for f in frames] == [float(f[keys.EXPERT_ACTION][0]) < -3.0 for f in frames]

    def test_random_without_expert_labels_and_seeded_per_episode(self):
        config = {"expert_labels": False, "confounders": {"brake_cue": True, "brake_cue_rate": 0.3}}
        env = make("EmgBrake", config)
        policy = lambda obs: np.array([0.5, 0.0], np.float32)  # noqa: E731
        first, _ = rollout(env, seed=4, steps=150, policy=policy)
        again, _ = rollout(env, seed=4, steps=150, policy=policy)
        other, _ = rollout(env, seed=5, steps=150, policy=policy)
        lit = [cue_lit(f) for f in first]
        assert lit == [cue_lit(f) for f in again]
        assert lit != [cue_lit(f) for f in other][: len(lit)]
        assert 0.15 < np.mean(lit) < 0.45, np.mean(lit)
        assert not any(cue_lit(f) for f in rollout(make("EmgBrake", {**config, "confounders": {
            "brake_cue": True, "brake_cue_rate": 0.0}}), seed=4, steps=20, policy=policy)[0])

    def test_active_and_not_sensor_noise(self):
        cue = Confounders(brake_cue=True)
        assert cue.active and not cue.sensor_noise
        assert Confounders(bev_noise=0.1).sensor_noise


class TestSampler:
    def test_reset_draws_offset(self):
        sampler = ConfounderSampler(Confounders(position_jitter=2.0))
        sampler.reset(np.random.default_rng(0))
        first = sampler.offset.copy()
        sampler.reset(np.random.default_rng(0))
        np.testing.assert_array_equal(first, sampler.offset)
        assert np.abs(first).max() > 0

    def test_inactive_returns_input(self):
        obs = {keys.OBS_BEV: np.ones((7, 4, 4), np.float32)}
        sampler = ConfounderSampler(Confounders())
        sampler.reset(np.random.default_rng(0))
        assert sampler.apply(obs) is obs

    @pytest.mark.parametrize("resolution", [0.5, 1.0, 2.0])
    def test_jitter_shift_in_pixels(self, resolution):
        sampler = ConfounderSampler(Confounders(position_jitter=1.0), bev_resolution=resolution)
        sampler.reset(np.random.default_rng(0))
        sampler.offset = np.array([2.0, -2.0])  # 2 m ahead, 2 m to the right
        bev = np.zeros((7, 16, 16), np.uint8)
        bev[3, 8, 8] = keys.BEV_SCALE
        out = sampler.apply({keys.OBS_BEV: bev})[keys.OBS_BEV]
        k = int(round(2.0 / resolution))
        assert out[3, 8 - k, 8 + k] == keys.BEV_SCALE and int(out.sum()) == keys.BEV_SCALE
