"""Env speed: steps/s of every ability with all observations and expert labels, vs a reference.

For every ability, in one run and one process pinned to one core:

1. **full**: the registered dell env (BEV, objects, ego features, aux labels and the privileged
   expert computed at every step), driven by its own expert action for ``--steps`` steps over
   consecutive seeded routes;
2. **reference**: the same env with ``config={"reference_observation": True}``: the same road
   and traffic with highway-env's default ``Kinematics`` observation and no expert labels,
   replaying the recorded actions of step 1 on the same route seeds, so both runs drive the same
   trajectories (the ``replay`` column counts the episodes whose length and ending matched).

Only ``env.step`` is timed (resets and a few untimed warm-up steps per env are excluded); the
two envs alternate episode by episode, so a change of machine load affects both alike.
Targets (issue 2): full >= 150 steps/s on one core, and full >= 2x reference.

Usage:
    python benchmarks/env_speed.py                 # all abilities, 1000 steps each
    python benchmarks/env_speed.py --steps 300 --abilities Merge,TSign --json speed.json
    python benchmarks/env_speed.py --repeats 3     # best of 3 on a noisy (shared) machine
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass

import gymnasium as gym
import numpy as np

import dell_rl  # noqa: F401  (registers the envs)
from dell_rl.data.atomic import write_json_atomic
from dell_rl.data.keys import ABILITIES, EXPERT_ACTION, task_id
from dell_rl.envs import env_id
from dell_rl.envs.seeds import eval_seeds

MIN_STEPS_PER_S = 150.0
MIN_RATIO = 2.0
#: seeds of the benchmark routes: evaluation seed 63, so no training route and no default
#: evaluation route (seed 0) is used
BENCH_EVAL_SEED = 63
MAX_EPISODES = 10_000


@dataclass
class Result:
    ability: str
    full_steps: int
    full_steps_per_s: float
    reference_steps: int
    reference_steps_per_s: float
    ratio: float
    episodes: int
    replay_matched: int
    passes_speed: bool
    passes_ratio: bool


def _pin_one_core() -> int | None:
    """Pin this process (all its threads) to one CPU (Linux); return it, or None elsewhere."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    cpu = sorted(os.sched_getaffinity(0))[0]
    os.sched_setaffinity(0, {cpu})
    return cpu


def _expert_action(obs) -> np.ndarray:
    return np.asarray(obs[EXPERT_ACTION[0]][EXPERT_ACTION[1]], np.float32).copy()


def _full_episode(env: gym.Env, seed: int, max_steps: int):
    """Drive the expert on route ``seed``; return (step seconds, actions, terminated)."""
    obs, _ = env.reset(seed=seed)
    actions: list[np.ndarray] = []
    elapsed, terminated = 0.0, False
    while len(actions) < max_steps:
        action = _expert_action(obs)
        t0 = time.perf_counter()
        obs, _, terminated, truncated, _ = env.step(action)
        elapsed += time.perf_counter() - t0
        actions.append(action)
        if terminated or truncated:
            break
    return elapsed, actions, bool(terminated)


def _replay_episode(env: gym.Env, seed: int, actions):
    """Replay ``actions`` on route ``seed``; return (step seconds, steps, terminated)."""
    env.reset(seed=seed)
    elapsed, n, terminated = 0.0, 0, False
    for action in actions:
        t0 = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        elapsed += time.perf_counter() - t0
        n += 1
        if terminated or truncated:
            break
    return elapsed, n, bool(terminated)


def bench(ability: str, steps: int, warmup: int, env_config: dict) -> Result:
    """Time ``steps`` full steps and their replay on the reference env, episode by episode.

    The two envs alternate per episode, so a change of machine load hits both alike.
    """
    full = gym.make(env_id(ability), config=dict(env_config))
    ref = gym.make(env_id(ability), config={**env_config, "reference_observation": True})
    seeds = eval_seeds(ability, MAX_EPISODES, seed=BENCH_EVAL_SEED)
    # untimed warm-up on a route outside the timed ones
    _, warm_actions, _ = _full_episode(full, seeds[-1], warmup)
    _replay_episode(ref, seeds[-1], warm_actions)
    full_s = ref_s = 0.0
    full_n = ref_n = episodes = matched = 0
    for seed in seeds[:-1]:
        if full_n >= steps:
            break
        dt, actions, terminated = _full_episode(full, seed, steps - full_n)
        full_s, full_n = full_s + dt, full_n + len(actions)
        dt, n, ref_terminated = _replay_episode(ref, seed, actions)
        ref_s, ref_n = ref_s + dt, ref_n + n
        episodes += 1
        matched += int(n == len(actions) and ref_terminated == terminated)
    full.close()
    ref.close()
    full_rate, ref_rate = full_n / full_s, ref_n / ref_s
    ratio = full_rate / ref_rate
    return Result(
        ability=ability,
        full_steps=full_n,
        full_steps_per_s=full_rate,
        reference_steps=ref_n,
        reference_steps_per_s=ref_rate,
        ratio=ratio,
        episodes=episodes,
        replay_matched=matched,
        passes_speed=full_rate >= MIN_STEPS_PER_S,
        passes_ratio=ratio >= MIN_RATIO,
    )


def best_of(ability: str, steps: int, warmup: int, env_config: dict, repeats: int) -> Result:
    """:func:`bench` ``repeats`` times; keep the best steps/s of each env (noise only slows)."""
    runs = [bench(ability, steps, warmup, env_config) for _ in range(repeats)]
    full = max(runs, key=lambda r: r.full_steps_per_s)
    ref = max(runs, key=lambda r: r.reference_steps_per_s)
    ratio = full.full_steps_per_s / ref.reference_steps_per_s
    return Result(
        ability=ability,
        full_steps=full.full_steps,
        full_steps_per_s=full.full_steps_per_s,
        reference_steps=ref.reference_steps,
        reference_steps_per_s=ref.reference_steps_per_s,
        ratio=ratio,
        episodes=full.episodes,
        replay_matched=min(r.replay_matched for r in runs),
        passes_speed=full.full_steps_per_s >= MIN_STEPS_PER_S,
        passes_ratio=ratio >= MIN_RATIO,
    )


def format_table(results: list[Result]) -> str:
    head = (
        f"{'ability':<10} {'full st/s':>10} {'ref st/s':>10} {'ratio':>7} {'replay':>9} "
        f"{'>=' + format(MIN_STEPS_PER_S, 'g') + '/s':>8} {'>=' + format(MIN_RATIO, 'g') + 'x':>6}"
    )
    rows = [head]
    for r in results:
        rows.append(
            f"{r.ability:<10} {r.full_steps_per_s:>10.1f} {r.reference_steps_per_s:>10.1f} "
            f"{r.ratio:>7.2f} {f'{r.replay_matched}/{r.episodes}':>9} "
            f"{'PASS' if r.passes_speed else 'FAIL':>8} {'PASS' if r.passes_ratio else 'FAIL':>6}"
        )
    return "\n".join(rows)


def _versions() -> dict:
    from importlib import metadata

    out = {"python": platform.python_version(), "platform": platform.platform(),
           "processor": platform.processor() or platform.machine()}
    for dist in ("dell-rl", "highway-env", "gymnasium", "numpy"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = None
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=1000, help="timed steps per ability (default 1000)")
    parser.add_argument("--warmup", type=int, default=20, help="untimed warm-up steps per env (default 20)")
    parser.add_argument("--repeats", type=int, default=1,
                        help="runs per ability; the best steps/s of each env is kept (default 1)")
    parser.add_argument("--abilities", default=",".join(ABILITIES), help="comma-separated (default all)")
    parser.add_argument("--env-config", default="{}", help="JSON object merged into every env config")
    parser.add_argument("--json", default=None, metavar="FILE", help="also write the results here")
    parser.add_argument("--strict", action="store_true", help="exit 1 if any target is missed")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.warmup < 0 or args.repeats < 1:
        parser.error("--steps and --repeats must be >= 1, --warmup >= 0")
    abilities = [a.strip() for a in args.abilities.split(",") if a.strip()]
    try:
        for a in abilities:
            task_id(a)
        env_config = json.loads(args.env_config)
    except (ValueError, json.JSONDecodeError) as err:
        parser.error(str(err))
    if not isinstance(env_config, dict) or "reference_observation" in env_config:
        parser.error("--env-config must be a JSON object without 'reference_observation'")

    cpu = _pin_one_core()
    print(f"env speed, one process on CPU {cpu}, {args.steps} timed steps per ability", flush=True)
    results = []
    for a in abilities:
        results.append(best_of(a, args.steps, args.warmup, env_config, args.repeats))
        print(f"  {a}: {results[-1].full_steps_per_s:.0f} / {results[-1].reference_steps_per_s:.0f} steps/s",
              file=sys.stderr, flush=True)
    print(format_table(results))
    ok = all(r.passes_speed and r.passes_ratio for r in results)
    print(f"targets: full >= {MIN_STEPS_PER_S:g} steps/s and >= {MIN_RATIO:g}x reference: "
          f"{'all PASS' if ok else 'some FAIL'}")
    if args.json:
        write_json_atomic(args.json, {
            "results": [asdict(r) for r in results],
            "targets": {"min_steps_per_s": MIN_STEPS_PER_S, "min_ratio": MIN_RATIO},
            "config": {"steps": args.steps, "warmup": args.warmup, "env_config": env_config,
                       "repeats": args.repeats, "cpu": cpu, "bench_eval_seed": BENCH_EVAL_SEED},
            "versions": _versions(),
        })
        print(f"wrote {args.json}")
    return 1 if (args.strict and not ok) else 0


if __name__ == "__main__":
    sys.exit(main())
