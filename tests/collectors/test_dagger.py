"""DAgger rounds: the learner drives part of the time, the expert labels every visited state."""

import pytest
import torch
from tensordict.nn import TensorDictModule

from dell_rl.collectors import collect_task
from dell_rl.collectors.dagger import BetaMixture, ConstantAction, collect_dagger
from dell_rl.data import keys
from dell_rl.data.storage import StorageError, TaskStorage

SMALL = {"observation": {"bev_size": 32, "max_objects": 8}}
LEARNER_ACTION = [1.5, 0.05]  # accelerate and drift left: not what the expert does


def learner():
    return TensorDictModule(ConstantAction(LEARNER_ACTION), in_keys=[keys.OBS_EGO], out_keys=[keys.ACTION])


@pytest.fixture
def storage(tmp_path):
    collect_task("Merge", 60, tmp_path, progress=False, env_config=SMALL, headroom=2000)
    return tmp_path


@pytest.mark.parametrize("envs", [1, 3])
def test_round_labels_learner_states_with_the_expert(storage, envs):
    before = TaskStorage.open(storage / "Merge")
    n0 = len(before)
    st = collect_dagger(learner(), "Merge", 150, storage, beta=0.5, env_config=SMALL, progress=False,
                        envs_per_worker=envs)
    assert st.meta["rounds"][-1]["envs_per_worker"] == envs
    assert len(st) >= n0 + 150
    new = st[n0:len(st)]
    source, action, expert = new[keys.SOURCE], new[keys.ACTION], new[keys.EXPERT_ACTION]
    assert set(source.unique().tolist()) == {0, 1}
    learner_rows = source == 1
    # where the learner drove, its action was executed; the label is still the expert's
    assert torch.allclose(action[learner_rows], torch.tensor(LEARNER_ACTION).expand(int(learner_rows.sum()), 2))
    assert not torch.allclose(expert[learner_rows], action[learner_rows])
    assert torch.equal(action[~learner_rows], expert[~learner_rows])
    assert (new[keys.ROUND] == 1).all() and (st[:n0][keys.ROUND] == 0).all()
    assert len(set(st.episode_ids)) == st.meta["episodes"]  # no episode id reused across rounds
    assert st.meta["rounds"][-1]["beta"] == 0.5


def test_per_episode_mixing_keeps_one_driver_per_episode(storage):
    n0 = len(TaskStorage.open(storage / "Merge"))
    st = collect_dagger(learner(), "Merge", 200, storage, beta=0.5, per="episode", env_config=SMALL, progress=False)
    new = st[n0:len(st)]
    for ep in new[keys.EPISODE].unique():
        assert new[keys.SOURCE][new[keys.EPISODE] == ep].unique().numel() == 1


def test_mixture_is_deterministic_and_bounded():
    mix = BetaMixture(learner(), beta=0.3, seed=7)
    e, s = torch.arange(200), torch.arange(200)
    a, b = mix._expert_drives(e, s), mix._expert_drives(e, s)
    assert torch.equal(a, b) and 0.15 < a.float().mean() < 0.45
    with pytest.raises(ValueError, match="beta"):
        BetaMixture(learner(), beta=1.5)


def test_room_and_config_are_checked(storage):
    with pytest.raises(StorageError, match="headroom"):
        collect_dagger(learner(), "Merge", 10**6, storage, beta=0.5, env_config=SMALL, progress=False)
    with pytest.raises(StorageError, match="another env config"):
        collect_dagger(learner(), "Merge", 10, storage, beta=0.5, env_config={}, progress=False)


def test_keep_unfinished_commits_the_running_episodes_cut_where_the_round_ends(storage):
    """A learner that stands still finishes no episode before the time limit: a round that keeps
    only finished episodes drives on until some end and throws away the steps of the others;
    with ``keep_unfinished`` the round stops at its frames and stores every step it drove."""
    n0 = len(TaskStorage.open(storage / "Merge"))
    standing = TensorDictModule(ConstantAction([-5.0, 0.0]), in_keys=[keys.OBS_EGO], out_keys=[keys.ACTION])
    st = collect_dagger(standing, "Merge", 150, storage, beta=0.0, env_config=SMALL, progress=False,
                        envs_per_worker=2, steps_per_batch=100, keep_unfinished=True)
    record = st.meta["rounds"][-1]
    assert record["keep_unfinished"] and record["cut_episodes"] == 2 and record["episodes"] == 0
    assert record["success_rate"] is None
    assert len(st) - n0 == record["frames"] == record["env_steps"] == 200  # no step thrown away
    new = st[n0:len(st)]
    for ep in new[keys.EPISODE].unique():
        rows = new[new[keys.EPISODE] == ep]
        assert torch.equal(rows[keys.STEP], torch.arange(rows.shape[0]))
        done, truncated = rows["next", "done"].flatten(), rows["next", "truncated"].flatten()
        assert done[-1] and truncated[-1] and not done[:-1].any()  # cut at its last frame
        assert not rows["next", "terminated"].any()
    assert (new[keys.SOURCE] == 1).all()


def test_keep_unfinished_needs_finish_order(storage):
    from dell_rl.collectors.collect import _run_round

    with pytest.raises(ValueError, match="keep_unfinished needs in_route_order=False"):
        _run_round(TaskStorage.open(storage / "Merge"), "Merge", 10, learner(), "x", 1, 0, SMALL, False, 100,
                   in_route_order=True, keep_unfinished=True)


class SlowOnSomeRoutes(torch.nn.Module):
    """The learner's action, ``delay`` seconds late on a step where a sub-env drives one of the
    routes ``≡ slow (mod every)``: with two workers of two sub-envs, worker 1's routes."""

    def __init__(self, delay: float, every: int = 4, slow=(2, 3)):
        super().__init__()
        self.delay, self.every, self.slow = delay, every, tuple(slow)

    def forward(self, episode, ego):
        import time

        if self.delay and any(int(e) % self.every in self.slow for e in episode.reshape(-1)):
            time.sleep(self.delay)
        return torch.tensor(LEARNER_ACTION).expand(ego.shape[0], 2)


def test_a_finish_order_round_with_two_workers_does_not_depend_on_their_speed(tmp_path):
    """The workers step in lockstep: a round whose worker 1 is slowed down commits the frames a
    round at full speed commits, cut episodes included (free-running workers would let worker 0's
    episodes finish first and fill the round)."""
    import shutil

    collect_task("Merge", 60, tmp_path / "fast", progress=False, env_config=SMALL, headroom=2000)
    shutil.copytree(tmp_path / "fast", tmp_path / "slow")
    rounds = {}
    for name, delay in (("fast", 0.0), ("slow", 0.02)):
        n0 = len(TaskStorage.open(tmp_path / name / "Merge"))
        policy = TensorDictModule(SlowOnSomeRoutes(delay), in_keys=[keys.EPISODE, keys.OBS_EGO],
                                  out_keys=[keys.ACTION])
        st = collect_dagger(policy, "Merge", 240, tmp_path / name, beta=0.0, env_config=SMALL, progress=False,
                            workers=2, envs_per_worker=2, steps_per_batch=40, keep_unfinished=True)
        rounds[name] = st[n0:len(st)]
    fast, slow = rounds["fast"], rounds["slow"]
    assert fast.shape == slow.shape and fast.shape[0] >= 240
    for key in (keys.EPISODE, keys.STEP, keys.ACTION, keys.EXPERT_ACTION, ("next", "truncated")):
        assert torch.equal(fast[key], slow[key]), key
