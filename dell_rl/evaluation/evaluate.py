"""Closed-loop evaluation of a policy on fixed, seeded evaluation routes, in worker processes.

Routes come from :func:`dell_rl.envs.seeds.eval_seeds`, disjoint from every training seed by
construction. ``workers > 1`` runs the routes in a process pool: the policy (and the env
factory) are pickled to each worker once, worker ``w`` drives routes ``w, w + workers, ...``
and sends every record back as its route ends (the progress bar). The workers are forked from
a ``forkserver`` that imported torch and this package once (:mod:`dell_rl.evaluation.workers`;
the first evaluation of the process starts it), so later calls do not pay a fresh
interpreter's imports and exit per worker. Each worker drives ``envs_per_worker`` routes in
lockstep with one policy call per step for all of them
(:class:`~dell_rl.evaluation.rollout.LockstepRoutes`; 8 for a ``batched`` policy, such as every
model policy of this package). Every route seeds the global RNGs with its route seed and the
workers run torch on one thread (the in-process run too, for its duration), so the records are
a function of the policy, the routes and the layout (``workers``, ``envs_per_worker``) —
``wall_time`` aside; with one env per worker they are identical whatever ``workers`` is, and a
deterministic policy gives the same records for any layout up to the float rounding of a
batched forward. A policy that is not ``privileged`` drives envs made without the expert's
labels (``expert_labels: false``), a third cheaper per step.

Example:
    >>> from dell_rl.evaluation import evaluate
    >>> result = evaluate("expert", ["Merge"], routes_per_ability=1, seed=0, workers=1,
    ...                   progress=False)  # doctest: +SKIP
    >>> sorted(result.summary["ability_success_rate"])  # doctest: +SKIP
    ['Merge']
"""

from __future__ import annotations

import pickle
import queue
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field

import torch
from tqdm.auto import tqdm

from dell_rl.cluster import check_backend
from dell_rl.data.keys import ABILITIES, task_id
from dell_rl.envs.seeds import eval_seeds
from dell_rl.evaluation.policies import Policy, make_policy
from dell_rl.evaluation.records import RouteRecord, format_table, summarize
from dell_rl.evaluation.rollout import EnvFactory, LockstepRoutes, make_eval_env
from dell_rl.evaluation.workers import one_torch_thread, single_threaded_children, worker_context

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


#: routes a worker drives in lockstep for a ``batched`` policy when ``envs_per_worker`` is None
DEFAULT_ENVS_PER_WORKER = 8
_WORKER: dict = {}


def _init_worker(payload: bytes, results) -> None:
    torch.set_num_threads(1)
    import dell_rl  # noqa: F401  (registers the envs in the spawned process)

    policy, env_config, make_env, envs, device = pickle.loads(payload)
    policy = _placed(policy, device)
    _WORKER.update(runner=LockstepRoutes(policy, make_env, env_config, envs), results=results)


def _run_jobs(indexed: list[tuple]) -> int:
    """Drive one worker's share of the routes, sending each record as it ends."""
    runner, results = _WORKER["runner"], _WORKER["results"]
    for position, record in _drive(runner, [job[:-1] for job in indexed]):
        results.put((indexed[position][-1], record))
    return len(indexed)


def _drive(runner: LockstepRoutes, jobs: list[tuple]):
    """``runner.run(jobs)`` with errors that name the route set."""
    try:
        yield from runner.run(jobs)
    except Exception as err:
        raise RuntimeError(f"evaluation of {len(jobs)} routes ({jobs[0][0]} seed {jobs[0][2]}, ...) failed: "
                           f"{type(err).__name__}: {err}") from err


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
    envs_per_worker: int | None = None,
    backend: str = "local",
    device: str | torch.device = "cpu",
    start_method: str | None = None,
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
            default (for a policy that is not ``privileged`` it is made without the expert's
            labels, which such a policy never sees: ``expert_labels: false``).
        envs_per_worker: routes each worker drives in lockstep, one policy call per step for
            all of them (:class:`~dell_rl.evaluation.rollout.LockstepRoutes`); default
            :data:`DEFAULT_ENVS_PER_WORKER` for a ``batched`` policy, 1 otherwise.
        backend: ``"local"`` (worker processes of this machine) or ``"ray"`` (``workers`` Ray
            tasks on the cluster :func:`dell_rl.cluster.ray_session` connects to, with the same
            shares of the routes: the same records).
        device: where a model policy runs its batched forward in every worker (``"cuda"``:
            each worker process drives its lockstep batch on the GPU; observations and the
            controller stay on the CPU).
        start_method: how the local worker processes start: ``"forkserver"`` (the default
            where the platform has it: forked from a server that imported this package once
            per process) or ``"spawn"`` (a fresh interpreter per worker and call, the default
            elsewhere). The records are the same either way.

    Returns:
        :class:`EvaluationResult` with the per-route records, the summary (percent values,
        see :func:`~dell_rl.evaluation.records.summarize`) and the evaluation config.

    Raises:
        ValueError: unknown ability or policy name, routes_per_ability < 1, workers < 1, a seed
            outside [0, 64), an unpicklable policy with workers > 1 (or on Ray), an unknown
            backend or start method.
        ImportError: ``backend="ray"`` without Ray installed.
    """
    backend = check_backend(backend)
    context = worker_context(start_method)
    device = str(torch.device(device))
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"evaluation device {device!r}, but no CUDA device is visible; use 'cpu'")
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
    batched = bool(getattr(policy, "batched", False))
    if envs_per_worker is None:
        envs_per_worker = DEFAULT_ENVS_PER_WORKER if batched else 1
    envs_per_worker = _check_int("envs_per_worker", envs_per_worker, 1)
    if env_config is not None and not isinstance(env_config, Mapping):
        raise ValueError(f"env_config must be a dict or None, got {type(env_config).__name__}")
    env_config = dict(env_config or {})
    run_config = dict(env_config)
    if make_env is make_eval_env and not getattr(policy, "privileged", False):
        run_config.setdefault("expert_labels", False)

    jobs = route_jobs(abilities, routes_per_ability, seed)
    workers = min(workers, len(jobs))
    envs_per_worker = min(envs_per_worker, -(-len(jobs) // workers))
    config = {
        "policy": policy_name,
        "abilities": abilities,
        "routes_per_ability": routes_per_ability,
        "seed": seed,
        "workers": workers,
        "envs_per_worker": envs_per_worker,
        "env_config": env_config,
        "backend": backend,
        "device": device,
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
        if backend == "ray":
            _evaluate_on_ray(policy, run_config, make_env, envs_per_worker, device, workers, jobs, done)
        elif workers == 1:
            _evaluate_in_process(LockstepRoutes(policy, make_env, run_config, envs_per_worker), jobs, done,
                                 device)
        else:
            _evaluate_in_workers(policy, run_config, make_env, envs_per_worker, device, workers, jobs, done,
                                 context)
    finally:
        bar.close()
    config["wall_time"] = time.perf_counter() - start
    return EvaluationResult(records=list(records), summary=summarize(records), config=config)


def _evaluate_in_process(runner: LockstepRoutes, jobs, done, device: str) -> None:
    module = runner.policy if isinstance(runner.policy, torch.nn.Module) else None
    was_training = module.training if module is not None else False
    home = next(iter(module.parameters()), torch.empty(0)).device if module is not None else None
    _placed(runner.policy, device)
    try:
        with one_torch_thread():
            for i, record in _drive(runner, list(jobs)):
                done(i, record)
    finally:
        runner.close()
        if module is not None:
            module.train(was_training).to(home)


def _placed(policy, device: str):
    """A worker's policy in eval mode on ``device`` (a module's weights; other policies as
    they are)."""
    if isinstance(policy, torch.nn.Module):
        policy.eval().to(device)
    return policy


def _payload(policy, env_config, make_env, envs, device: str, where: str) -> bytes:
    try:
        return pickle.dumps((policy, env_config, make_env, envs, device))
    except Exception as err:
        raise ValueError(
            f"{where} needs a picklable policy and make_env (no lambdas or "
            f"local functions); pickling failed: {err}. Use workers=1 instead."
        ) from err


def _shares(jobs, workers: int) -> list[list[tuple]]:
    """Worker ``w``'s routes ``w, w + workers, ...`` in list order, each tagged with its
    position: a fixed share, so the lockstep batches, and with them the records, do not depend
    on timing or on where the worker runs."""
    indexed = [(*job, i) for i, job in enumerate(jobs)]
    return [indexed[w::workers] for w in range(workers)]


def _ray_share(payload: bytes, share: list[tuple]):
    """One worker's share on a Ray worker: yields ``(position, record)`` as routes end."""
    torch.set_num_threads(1)
    import dell_rl  # noqa: F401  (registers the envs in the Ray worker)

    policy, env_config, make_env, envs, device = pickle.loads(payload)
    policy = _placed(policy, device)
    runner = LockstepRoutes(policy, make_env, env_config, envs)
    try:
        for position, record in _drive(runner, [job[:-1] for job in share]):
            yield share[position][-1], record
    finally:
        runner.close()


def _evaluate_on_ray(policy, env_config, make_env, envs, device, workers, jobs, done) -> None:
    """The shares of :func:`_evaluate_in_workers` as ``workers`` Ray tasks, each streaming
    its records back as its routes end."""
    from dell_rl.cluster import ray_session

    payload = _payload(policy, env_config, make_env, envs, device, "backend='ray'")
    with ray_session() as ray:
        # a Ray task that asks for no GPU sees none (CUDA_VISIBLE_DEVICES is emptied): the
        # shares of a CUDA evaluation each ask for their part of one
        gpus = 1.0 / workers if device.startswith("cuda") else 0
        task = ray.remote(num_cpus=1, num_gpus=gpus, num_returns="streaming")(_ray_share)
        ref = ray.put(payload)
        streams = [task.remote(ref, share) for share in _shares(jobs, workers) if share]
        while streams:
            ready, _ = ray.wait(streams, num_returns=1)
            for stream in ready:
                try:
                    item = next(stream)
                except StopIteration:
                    streams.remove(stream)
                    continue
                done(*ray.get(item))


def _evaluate_in_workers(policy, env_config, make_env, envs, device, workers, jobs, done, ctx) -> None:
    """The workers' :func:`_shares` in processes of ``ctx``; each sends every record as its
    route ends."""
    payload = _payload(policy, env_config, make_env, envs, device, f"workers={workers}")
    results = ctx.Queue()
    shares = _shares(jobs, workers)
    # an executor, not a Pool: a worker that dies (killed, out of memory, a script without the
    # ``if __name__ == "__main__":`` guard re-running itself in the spawned child) breaks the
    # executor and raises here; a Pool respawned it and the evaluation waited forever
    # workers (and a forkserver not started yet) start at submit: inside, so they see it
    with single_threaded_children():
        pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker, initargs=(payload, results))
        futures = [pool.submit(_run_jobs, share) for share in shares]
    with pool:
        received = 0
        while received < len(jobs):
            try:
                i, record = results.get(timeout=0.2)
            except queue.Empty:
                ended = [f for f in futures if f.done()]
                try:
                    for f in ended:
                        f.result()  # re-raises a worker's error
                except BrokenProcessPool as err:
                    raise RuntimeError(
                        "an evaluation worker process died (killed, out of memory, or a script "
                        "that starts the evaluation without an `if __name__ == \"__main__\":` "
                        "guard, which spawned workers re-run); run with workers=1 to see the "
                        "error in this process"
                    ) from err
                if len(ended) == len(futures) and results.empty():
                    raise RuntimeError("an evaluation worker ended without sending all its routes") from None
                continue
            done(i, record)
            received += 1
        for f in futures:
            f.result()
