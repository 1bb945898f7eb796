"""Closed-loop evaluation speed of a learned policy: lockstep batches against one env at a time.

In one run, with the same policy on the same evaluation routes and the same workers:

1. **reference** (the evaluation before lockstep batching): every worker drives one route at a
   time with one batch-1 model forward per step, in envs that compute the expert's labels at
   every step (``envs_per_worker=1``, ``expert_labels: true``), in spawned worker processes;
2. **lockstep-spawn**: every worker drives ``--envs-per-worker`` routes at once with one
   batched forward per step, in envs without the expert, in spawned workers;
3. **lockstep**: the same in workers forked from the evaluation's forkserver (what
   ``dell_rl.evaluation.evaluate`` does for a learned policy now).

Each is timed as a whole ``evaluate`` call (pool start included) and reported as env steps/s
(the routes' steps over the wall time); the ratio lockstep / reference is printed. The
forkserver is started by one untimed evaluation of one route per worker before the timed
ones (a process's first evaluation starts it, ~3 s on the 2-core machine; a study's later
evaluations find it running).

4. **split** (``--split``): the lockstep routes once more, in this process on one thread, with
   the time in the policy step (observation batching, the batched forward, the controller)
   apart from the rest (the env steps and resets). From it, the rate lockstep could reach if
   the policy step cost nothing, ``workers × steps / env seconds``, over the reference: an
   upper bound of the ratio for this model and env (it assumes perfect scaling over workers). The routes
are the same; their step counts may differ a little, since the batched forward rounds
differently and a marginal route can end another way, so the ratio is of rates, not of times.
The three modes alternate ``--repeats`` times so that a change of load hits them all.

The policy is the model a ``dell task`` / ``dell lifelong`` run trained (``--run RUN_DIR``) or,
without one, an untrained model of ``--config`` (it leaves the road within seconds, so its
routes are short and the forward weighs less than in a trained policy's evaluation).

Usage::

    python benchmarks/eval_speed.py --run runs/task-default/finetune/EmgBrake/seed_0 --json runs/eval_speed.json
    python benchmarks/eval_speed.py --config default --routes 10
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import torch


def _policy(args):
    if args.run:
        from dell_rl.study.run_policy import load_run

        run = load_run(args.run)
        return run["policy"], run["config"], f"run {args.run}"
    from dell_rl.lifelong import make_strategy
    from dell_rl.study.config import load_config
    from dell_rl.study.protocol import model_for

    cfg = load_config(args.config)
    strategy = make_strategy(args.strategy, cfg.strategy_config(args.strategy))
    model = model_for(cfg, strategy, 0).cpu().eval()
    strategy.setup(model)
    return strategy.eval_policy(model), cfg, f"untrained {args.strategy} model of config {args.config}"


def measure(policy, abilities, routes, seed, workers, envs, env_config, start_method=None) -> dict:
    from dell_rl.evaluation import evaluate

    t0 = time.perf_counter()
    result = evaluate(policy, abilities, routes, seed=seed, workers=workers, env_config=env_config,
                      progress=False, envs_per_worker=envs, start_method=start_method)
    wall = time.perf_counter() - t0
    steps = sum(r.steps for r in result.records)
    return {"env_steps": steps, "wall_s": wall, "env_steps_per_s": steps / wall,
            "success_rate": result.summary["success_rate"]}


def split(policy, abilities, routes, seed, envs, env_config) -> dict:
    """Policy-step and env seconds of one in-process lockstep evaluation (module docstring)."""
    from dell_rl.data.keys import ABILITIES
    from dell_rl.evaluation.evaluate import route_jobs
    from dell_rl.evaluation.rollout import LockstepRoutes

    class Timed(LockstepRoutes):
        policy_s = 0.0

        def _act(self, slots):
            t = time.perf_counter()
            try:
                return super()._act(slots)
            finally:
                self.policy_s += time.perf_counter() - t

    runner = Timed(policy, env_config=env_config, envs=envs)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        t0 = time.perf_counter()
        records = [r for _, r in runner.run(route_jobs(list(abilities or ABILITIES), routes, seed))]
        wall = time.perf_counter() - t0
    finally:
        runner.close()
        torch.set_num_threads(threads)
    steps = sum(r.steps for r in records)
    return {"env_steps": steps, "wall_s": wall, "policy_s": runner.policy_s, "env_s": wall - runner.policy_s}


def main() -> None:
    from dell_rl.data.keys import ABILITIES

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", default=None, help="a run directory whose trained model drives")
    p.add_argument("--config", default="default", help="config of the untrained model (without --run)")
    p.add_argument("--strategy", default="finetune", help="strategy of the untrained model (without --run)")
    p.add_argument("--abilities", default=None, help="comma-separated (default: the run's ability or all five)")
    p.add_argument("--routes", type=int, default=10, help="routes per ability")
    p.add_argument("--seed", type=int, default=1, help="evaluation seed")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--envs-per-worker", type=int, default=8)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--split", action="store_true", help="also time the policy step apart from the env")
    p.add_argument("--json", default=None)
    args = p.parse_args()

    policy, cfg, what = _policy(args)
    abilities = args.abilities
    if abilities is None and args.run:
        results = os.path.join(args.run, "results.json")
        if os.path.exists(results):
            ability = json.load(open(results)).get("ability")
            abilities = [ability] if ability else None
    env = dict(cfg.data.env)
    lockstep_env = {**env, "expert_labels": False}
    warm_routes = -(-args.workers // len(abilities or ABILITIES))  # a route per worker
    measure(policy, abilities, warm_routes, args.seed, args.workers, 1, lockstep_env)  # starts the forkserver
    runs = {"reference": [], "lockstep-spawn": [], "lockstep": []}
    for _ in range(args.repeats):
        runs["reference"].append(measure(policy, abilities, args.routes, args.seed, args.workers, 1,
                                         {**env, "expert_labels": True}, "spawn"))
        runs["lockstep-spawn"].append(measure(policy, abilities, args.routes, args.seed, args.workers,
                                              args.envs_per_worker, lockstep_env, "spawn"))
        runs["lockstep"].append(measure(policy, abilities, args.routes, args.seed, args.workers,
                                        args.envs_per_worker, lockstep_env))
    rate = {k: sum(r["env_steps_per_s"] for r in v) / len(v) for k, v in runs.items()}
    out = {
        "policy": what, "abilities": abilities or "all", "routes_per_ability": args.routes,
        "workers": args.workers, "envs_per_worker": args.envs_per_worker, "runs": runs,
        "env_steps_per_s": rate, "ratio": rate["lockstep"] / rate["reference"],
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "torch": torch.__version__},
    }
    print(f"policy: {what}; {args.routes} routes per ability, {args.workers} workers")
    for k, v in runs.items():
        print(f"{k:14s} " + "  ".join(f"{r['env_steps_per_s']:7.1f} steps/s ({r['env_steps']} steps, "
                                        f"{r['wall_s']:.1f} s, SR {r['success_rate']:.0f} %)" for r in v))
    print(f"lockstep / reference: {out['ratio']:.2f}x")
    if args.split:
        sp = split(policy, abilities, args.routes, args.seed, args.envs_per_worker, {**env, "expert_labels": False})
        bound = args.workers * sp["env_steps"] / sp["env_s"]
        out["split"] = {**sp, "bound_env_steps_per_s": bound, "bound_ratio": bound / rate["reference"]}
        print(f"split (1 process, 1 thread, {sp['env_steps']} steps in {sp['wall_s']:.1f} s): policy step "
              f"{100 * sp['policy_s'] / sp['wall_s']:.0f} %, env {100 * sp['env_s'] / sp['wall_s']:.0f} %; "
              f"with a free policy step: at most {bound:.0f} steps/s on {args.workers} workers, "
              f"{out['split']['bound_ratio']:.2f}x the reference")
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
