"""evaluate(): bad input, determinism across workers, and the expert on the real envs."""

import json
import multiprocessing as mp
import os

import pytest
import torch
from tensordict import TensorDict
from tiny_env import make_tiny_env

from dell_rl.data.keys import ABILITIES
from dell_rl.envs.seeds import EVAL_SEED_BASE, eval_seeds
from dell_rl.evaluation import ExpertPlanPolicy, evaluate, route_jobs, summarize


class TestBadInput:
    @pytest.mark.parametrize(
        "kwargs, match",
        [
            ({"abilities": ["Merge", "Parking"]}, "unknown ability 'Parking'; choose one of EmgBrake"),
            ({"abilities": "Merge,Merge"}, "more than once: Merge"),
            ({"abilities": []}, "no ability given"),
            ({"routes_per_ability": 0}, "routes_per_ability must be >= 1, got 0"),
            ({"routes_per_ability": 2.5}, "routes_per_ability must be an integer"),
            ({"workers": 0}, "workers must be >= 1, got 0"),
            ({"seed": 64}, r"seed must be in \[0, 64\)"),
            ({"seed": -1}, r"seed must be in \[0, 64\)"),
            ({"env_config": [("a", 1)]}, "env_config must be a dict"),
            ({"start_method": "fork"}, "start_method must be 'forkserver' or 'spawn', got 'fork'"),
        ],
    )
    def test_value_errors(self, kwargs, match):
        args = {"abilities": ["Merge"], "routes_per_ability": 1, "seed": 0, "workers": 1,
                "progress": False} | kwargs
        with pytest.raises(ValueError, match=match):
            evaluate("expert", **args)

    def test_unknown_policy_name(self):
        with pytest.raises(ValueError, match="unknown policy 'random'; choose one of expert"):
            evaluate("random", ["Merge"], 1, 0, 1, progress=False)

    def test_unpicklable_policy_with_workers(self):
        def policy(td):
            return TensorDict({"action": torch.zeros(2)}, [])

        with pytest.raises(ValueError, match="picklable.*workers=1"):
            evaluate(policy, ["Merge"], 2, 0, 2, progress=False, make_env=make_tiny_env)


def test_route_jobs_are_eval_seeds():
    jobs = route_jobs(["TSign", "Merge"], 3, seed=5)
    assert [s for a, _, s in jobs if a == "TSign"] == eval_seeds("TSign", 3, seed=5)
    assert all(s >= EVAL_SEED_BASE for _, _, s in jobs)
    assert len({s for _, _, s in jobs}) == 6


class LinearPolicy(torch.nn.Module):
    """A module policy with dropout: evaluation must run it in eval mode."""

    def __init__(self):
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(12, 2), torch.nn.Dropout(0.9))
        torch.nn.init.zeros_(self.net[0].weight)
        torch.nn.init.constant_(self.net[0].bias, 1.0)

    def forward(self, td):
        return TensorDict({"action": self.net(td["obs", "ego"])}, [])


def test_module_policy_eval_mode_restored():
    policy = LinearPolicy().train()
    a = evaluate(policy, ["Merge", "TSign"], 2, 0, 1, progress=False, make_env=make_tiny_env)
    b = evaluate(policy, ["Merge", "TSign"], 2, 0, 1, progress=False, make_env=make_tiny_env)
    assert policy.training
    assert [r.without_timing() for r in a.records] == [r.without_timing() for r in b.records]


# --- the real envs -------------------------------------------------------------------------
ROUTES = 2


@pytest.fixture(scope="module")
def expert_in_process():
    return evaluate("expert", None, ROUTES, seed=0, workers=1, progress=False)


def test_records_in_job_order(expert_in_process):
    recs = expert_in_process.records
    assert [(r.ability, r.index) for r in recs] == [(a, i) for a in ABILITIES for i in range(ROUTES)]
    for a in ABILITIES:
        assert [r.seed for r in recs if r.ability == a] == eval_seeds(a, ROUTES, seed=0)
    for r in recs:
        assert 0.0 <= r.route_completion <= 100.0 and 0.0 <= r.driving_score <= r.route_completion + 1e-9
        assert r.steps > 0
        assert not r.success or (r.route_completion == pytest.approx(100.0) and not any(
            r.infraction_counts.values()))


def test_summary_matches_records(expert_in_process):
    s = expert_in_process.summary
    assert s == summarize(expert_in_process.records)
    assert set(s["ability_success_rate"]) == set(ABILITIES)
    assert s["multi_ability_success_rate"] == pytest.approx(
        sum(s["ability_success_rate"].values()) / len(ABILITIES))


def test_workers_give_identical_records(expert_in_process):
    two = evaluate("expert", None, ROUTES, seed=0, workers=2, progress=False)
    assert [r.without_timing() for r in two.records] == [
        r.without_timing() for r in expert_in_process.records]
    assert two.summary == expert_in_process.summary


def test_workers_give_identical_records_whatever_their_start_method(expert_in_process):
    spawned = evaluate("expert", ["Merge", "GiveWay"], ROUTES, seed=0, workers=2, progress=False,
                       start_method="spawn")
    wanted = [r for r in expert_in_process.records if r.ability in ("Merge", "GiveWay")]
    assert [r.without_timing() for r in spawned.records] == [r.without_timing() for r in wanted]


@pytest.mark.skipif("forkserver" not in mp.get_all_start_methods(), reason="no forkserver here")
def test_workers_fork_from_a_server_that_imported_the_package_on_one_thread(tmp_path):
    """Two evaluations: their workers (new ones each time) are children of one server, not of
    this process, find the model modules imported before anything needed them, and run one
    torch and one OpenMP thread."""
    from tiny_env import make_probing_env

    probes = []
    for call in range(2):
        (tmp_path / str(call)).mkdir()
        evaluate("expert", ["Merge"], 2, seed=0, workers=2, progress=False, make_env=make_probing_env,
                 env_config={"probe_dir": str(tmp_path / str(call))})
        probes.append([json.loads(p.read_text()) for p in (tmp_path / str(call)).glob("*.json")])
    assert all(probes) and not {p["pid"] for p in probes[0]} & {p["pid"] for p in probes[1]}
    parents = {p["parent"] for p in probes[0] + probes[1]}
    assert len(parents) == 1 and parents != {os.getpid()}
    assert all(p["preloaded"] and p["torch_threads"] == 1 and p["omp"] == "1" for p in probes[0] + probes[1])


def test_a_policy_with_more_tensors_than_a_forkserver_passes_descriptors_reaches_the_workers():
    """The policy travels to the workers as pickled bytes, not as torch's shared-memory file
    descriptors (a forkserver refuses more than 253 at once: "too many fds")."""
    from tiny_env import ManyTensorsExpert

    policy = ManyTensorsExpert(300)
    one, two = (evaluate(policy, ["Merge"], 2, seed=0, workers=w, progress=False, make_env=make_tiny_env)
                for w in (1, 2))
    assert [r.without_timing() for r in two.records] == [r.without_timing() for r in one.records]


def test_expert_plan_drives_a_real_env():
    result = evaluate(ExpertPlanPolicy(), ["Merge"], 1, seed=0, workers=1, progress=False)
    (r,) = result.records
    assert r.steps > 0 and r.route_completion > 0.0


def test_a_worker_that_dies_is_an_error_not_a_hang():
    from tiny_env import make_dying_env

    with pytest.raises(RuntimeError, match="evaluation worker process died.*workers=1"):
        evaluate("expert", ["Merge"], 2, seed=0, workers=2, progress=False, make_env=make_dying_env)
