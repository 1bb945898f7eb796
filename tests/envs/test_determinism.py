"""Same seed → the same episode (observations, expert labels, aux labels, infos)."""

import numpy as np
from env_helpers import assert_frames_equal, make, rollout

STEPS = 30


class TestDeterminism:
    def test_same_seed_same_episode(self, ability):
        frames_a, infos_a = rollout(make(ability), seed=11, steps=STEPS)
        frames_b, infos_b = rollout(make(ability), seed=11, steps=STEPS)
        assert len(frames_a) == len(frames_b) > 1
        for a, b in zip(frames_a, frames_b, strict=True):
            assert_frames_equal(a, b)
        assert infos_a == infos_b

    def test_reset_reuses_no_state(self, ability):
        """A second episode with the same seed in the same env equals the first."""
        env = make(ability)
        frames_a, infos_a = rollout(env, seed=4, steps=10)
        rollout(env, seed=5, steps=10)
        frames_b, infos_b = rollout(env, seed=4, steps=10)
        for a, b in zip(frames_a, frames_b, strict=True):
            assert_frames_equal(a, b)
        assert infos_a == infos_b

    def test_different_seeds_differ(self, ability):
        env = make(ability)
        frames_a, _ = rollout(env, seed=1, steps=5)
        frames_b, _ = rollout(env, seed=2, steps=5)
        assert any(
            not np.array_equal(a[k], b[k]) for a, b in zip(frames_a, frames_b, strict=True) for k in a
        )
        assert env.unwrapped.world is not None
