"""Closed-loop evaluation of a policy on fixed, seeded evaluation routes, in worker processes.

Routes come from :func:`dell_rl.envs.seeds.eval_seeds`, disjoint from every training seed by
construction. ``workers > 1`` runs the routes in a ``spawn`` process pool: the policy (and the
env factory) are pickled to each worker once, every worker keeps one env per ability, and routes
are dealt out one at a time so the progress bar and the load stay even. Every route seeds the
global RNGs with its route seed and the workers run torch on one thread (the in-process run too,
for its duration), so the records are identical whatever ``workers`` is — ``wall_time`` aside.

Example:
    >>> from dell_rl.evaluation import evaluate
    >>> result = evaluate("expert", ["Merge"], routes_per_ability=1, seed=0, workers=1,
    ...                   progress=False)  # doctest: +SKIP
    >>> sorted(result.summary["ability_success_rate"])  # doctest: +SKIP
    ['Merge']
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import pickle
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import torch
from tqdm.auto import tqdm

from dell_rl.control import WaypointController
from dell_rl.data.keys import ABILITIES, task_id
from dell_rl.envs.seeds import eval_seeds
from dell_rl.evaluation.policies import Policy, make_policy
from dell_rl.evaluation.records import RouteRecord, format_table, summarize
from dell_rl.evaluation.rollout import EnvFactory, make_eval_env, run_route

__all__ = ["evaluate", "EvaluationResult", "route_jobs"]

_NUM_EVAL_SEEDS = 64  # eval_seeds accepts evaluation seeds in [0, 64)


@dataclass
class EvaluationResult:
    """Records of every route (in job order: abilities as given, then route index) + summary."""

    records: list[RouteRecord]
    summary: dict
    config: dict = field(default_factory=dict)

    def table(self) -> str:
        """Per-ability table: routes, SR, DS, RC (see :func:`format_table`)."""
        return format_table(self.summary)

    def to_dict(self) -> dict:
        """JSON-ready ``{"summary", "routes", "config"}``."""
        return {
            "summary": self.summary,
            "routes": [r.to_dict() for r in self.records],
            "config": self.config,
        }


def _check_abilities(abilities) -> list[str]:
    if abilities is None:
        return list(ABILITIES)
    if isinstance(abilities, str):
        abilities = [a for a in abilities.split(",") if a.strip()]
    abilities = [str(a).strip() for a in abilities]
    if not abilities:
        raise ValueError(f"no ability given; choose from {', '.join(ABILITIES)}")
    for a in abilities:
        task_id(a)  # raises ValueError listing the valid ones
    dup = sorted({a for a in abilities if abilities.count(a) > 1})
    if dup:
        raise ValueError(f"abilities listed more than once: {', '.join(dup)}")
    return abilities


def _check_int(name: str, value, low: int, high: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if value < low or (high is not None and value >= high):
        bound = f">= {low}" if high is None else f"in [{low}, {high})"
        raise ValueError(f"{name} must be {bound}, got {value}")
    return value


def route_jobs(abilities: Sequence[str], routes_per_ability: int, seed: int) -> list[tuple]:
    """``(ability, index, route_seed)`` of every evaluation route, in job order.

    Example:
        >>> from dell_rl.envs.seeds import EVAL_SEED_BASE
        >>> jobs = route_jobs(["Merge", "TSign"], 2, seed=0)
        >>> [(a, i) for a, i, _ in jobs]
        [('Merge', 0), ('Merge', 1), ('TSign', 0), ('TSign', 1)]
        >>> all(s >= EVAL_SEED_BASE for _, _, s in jobs)
        True
    """
    return [
        (a, i, s)
        for a in abilities
        for i, s in enumerate(eval_seeds(a, routes_per_ability, seed=seed))
    ]


class _Runner:
    """Runs routes with one cached env per ability (one per worker process)."""

    def __init__(self, policy: Policy, env_config: Mapping | None, make_env: EnvFactory):
        self.policy = policy
        self.env_config = dict(env_config or {})
        self.make_env = make_env
        self.controller = WaypointController()
        self.envs: dict = {}

    def __call__(self, job: tuple) -> RouteRecord:
        ability, index, seed = job
        try:
            if ability not in self.envs:
                self.envs[ability] = self.make_env(ability, self.env_config)
            return run_route(
                self.policy, self.envs[ability], ability, seed, index=index,
                controller=self.controller,
            )
        except Exception as err:
            raise RuntimeError(
                f"evaluation route {ability} #{index} (seed {seed}) failed: "
                f"{type(err).__name__}: {err}"
            ) from err

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
        self.envs.clear()


_WORKER: _Runner | None = None
#: thread-pool sizes of the numeric libraries, read when a spawned worker imports them
_THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@contextlib.contextmanager
def _single_threaded_children():
    """Spawned children start with one BLAS / OpenMP thread each.

    Two workers with a default-sized OpenBLAS pool each oversubscribe the cores and ran the
    routes 2-3x slower than one process; the variables must be set before the child imports
    numpy, so they are set here around the pool's start and restored afterwards.
    """
    saved = {k: os.environ.get(k) for k in _THREAD_ENV}
    os.environ.update({k: "1" for k in _THREAD_ENV})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _init_worker(payload: bytes) -> None:
    global _WORKER
    torch.set_num_threads(1)
    import dell_rl  # noqa: F401  (registers the envs in the spawned process)

    policy, env_config, make_env = pickle.loads(payload)
    if isinstance(policy, torch.nn.Module):
        policy.eval()
    _WORKER = _Runner(policy, env_config, make_env)


def _run_job(job: tuple) -> tuple[int, RouteRecord]:
    assert _WORKER is not None, "worker not initialised"
    return job[-1], _WORKER(job[:-1])


def evaluate(
    policy: Policy | str,
    abilities: Sequence[str] | str | None = None,
    routes_per_ability: int = 10,
    seed: int = 0,
    workers: int = 1,
    env_config: Mapping | None = None,
    progress: bool = True,
    *,
    make_env: EnvFactory = make_eval_env,
) -> EvaluationResult:
    """Run ``policy`` closed-loop on ``routes_per_ability`` evaluation routes of each ability.

    Args:
        policy: a policy (see :mod:`dell_rl.evaluation.policies`) or a registered policy name.
            With ``workers > 1`` it must be picklable.
        abilities: ability names (a sequence or a comma-separated string); all five if None.
        routes_per_ability: evaluation routes per ability (>= 1).
        seed: evaluation seed in [0, 64): selects the fixed route set of every ability.
        workers: worker processes (>= 1); 1 runs in this process.
        env_config: config dict handed to every env (the env rejects unknown keys).
        progress: show a tqdm progress bar.
        make_env: picklable ``(ability, env_config) -> env``; the registered dell env by
            default.

    Returns:
        :class:`EvaluationResult` with the per-route records, the summary (percent values,
        see :func:`~dell_rl.evaluation.records.summarize`) and the evaluation config.

    Raises:
        ValueError: unknown ability or policy name, routes_per_ability < 1, workers < 1, a seed
            outside [0, 64), an unpicklable policy with workers > 1.
    """
    if isinstance(policy, str):
        policy_name = policy
        policy = make_policy(policy)
    else:
        policy_name = getattr(policy, "name", None) or type(policy).__name__
        if not callable(policy):
            raise ValueError(f"policy must be callable or a registered name, got {policy!r}")
    abilities = _check_abilities(abilities)
    routes_per_ability = _check_int("routes_per_ability", routes_per_ability, 1)
    seed = _check_int("seed", seed, 0, _NUM_EVAL_SEEDS)
    workers = _check_int("workers", workers, 1)
    if env_config is not None and not isinstance(env_config, Mapping):
        raise ValueError(f"env_config must be a dict or None, got {type(env_config).__name__}")
    env_config = dict(env_config or {})

    jobs = route_jobs(abilities, routes_per_ability, seed)
    workers = min(workers, len(jobs))
    config = {
        "policy": policy_name,
        "abilities": abilities,
        "routes_per_ability": routes_per_ability,
        "seed": seed,
        "workers": workers,
        "env_config": env_config,
    }
    start = time.perf_counter()
    bar = tqdm(total=len(jobs), desc="eval", unit="route", disable=not progress)
    successes = finished = 0
    records: list[RouteRecord | None] = [None] * len(jobs)

    def done(i: int, record: RouteRecord) -> None:
        nonlocal successes, finished
        records[i] = record
        successes += bool(record.success)
        finished += 1
        bar.set_postfix_str(f"SR {100.0 * successes / finished:.0f}%", refresh=False)
        bar.update(1)

    try:
        if workers == 1:
            _evaluate_in_process(policy, env_config, make_env, jobs, done)
        else:
            try:
                payload = pickle.dumps((policy, env_config, make_env))
            except Exception as err:
                raise ValueError(
                    f"workers={workers} needs a picklable policy and make_env (no lambdas or "
                    f"local functions); pickling failed: {err}. Use workers=1 instead."
                ) from err
            ctx = mp.get_context("spawn")
            with _single_threaded_children():
                pool = ctx.Pool(workers, initializer=_init_worker, initargs=(payload,))
            with pool:
                indexed = [(*job, i) for i, job in enumerate(jobs)]
                for i, record in pool.imap_unordered(_run_job, indexed, chunksize=1):
                    done(i, record)
    finally:
        bar.close()
    config["wall_time"] = time.perf_counter() - start
    return EvaluationResult(records=list(records), summary=summarize(records), config=config)


def _evaluate_in_process(policy, env_config, make_env, jobs, done) -> None:
    runner = _Runner(policy, env_config, make_env)
    threads = torch.get_num_threads()
    module = policy if isinstance(policy, torch.nn.Module) else None
    was_training = module.training if module is not None else False
    torch.set_num_threads(1)
    if module is not None:
        module.eval()
    try:
        for i, job in enumerate(jobs):
            done(i, runner(job))
    finally:
        runner.close()
        torch.set_num_threads(threads)
        if module is not None:
            module.train(was_training)
