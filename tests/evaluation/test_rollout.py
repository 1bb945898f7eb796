"""run_route on a tiny fake env that follows the dell env contract (error paths, privacy)."""

import pytest
import torch
from tensordict import TensorDict
from tiny_env import TinyEnv

from dell_rl.data import keys
from dell_rl.evaluation import observation_tensordict, run_route


class Recorder:
    """Non-privileged: remembers the keys it was shown."""

    def __init__(self, action=(1.0, 0.0)):
        self.action = torch.tensor(action)
        self.seen = set()
        self.resets = 0

    def reset(self):
        self.resets += 1

    def __call__(self, td):
        self.seen |= {k if isinstance(k, str) else k[0] for k in td.keys()}
        return TensorDict({"action": self.action}, [])


def test_expert_route_record():
    from dell_rl.evaluation import ExpertPolicy

    r = run_route(ExpertPolicy(), TinyEnv(), "Merge", seed=5, index=2)
    assert (r.ability, r.index, r.seed, r.success) == ("Merge", 2, 5, True)
    assert r.steps > 0 and r.wall_time > 0
    r2 = run_route(ExpertPolicy(), TinyEnv(), "Merge", seed=5, index=2)
    assert r.without_timing() == r2.without_timing()


def test_non_privileged_policy_sees_no_labels():
    p = Recorder()
    run_route(p, TinyEnv(), "TSign", seed=0)
    assert p.seen == {"obs", "task", "step"}
    assert p.resets == 1


def test_observation_tensordict_types():
    env = TinyEnv()
    obs, _ = env.reset(seed=0)
    td = observation_tensordict(obs, task=keys.task_id("GiveWay"), step=7, privileged=True)
    assert td.batch_size == torch.Size([])
    assert td["aux", "boxes_mask"].dtype == torch.bool
    assert td["obs", "ego"].dtype == torch.float32
    assert int(td["task"]) == 4 and int(td["step"]) == 7
    obs["obs"]["ego"][0] = 99.0  # the TensorDict does not alias the env's arrays
    assert float(td["obs", "ego"][0]) != 99.0


def test_non_finite_action_is_an_error():
    with pytest.raises(ValueError, match="non-finite action"):
        run_route(Recorder(action=(float("nan"), 0.0)), TinyEnv(), "Merge", seed=0)


def test_bad_policy_output_names_the_route():
    def bad(td):
        return TensorDict({"oops": torch.zeros(1)}, [])

    with pytest.raises(ValueError, match="Merge route seed 3, step 0.*neither 'action'"):
        run_route(bad, TinyEnv(), "Merge", seed=3)


def test_env_without_scoring_info_is_an_error():
    from dell_rl.evaluation import ExpertPolicy

    with pytest.raises(RuntimeError, match="without.*route_completion"):
        run_route(ExpertPolicy(), TinyEnv(end_info=False), "Merge", seed=0)
