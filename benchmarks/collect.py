"""Collection speed: env steps/s of the raw env loop, the 1-worker and the 2-worker collector.

In one run, on one ability and the same env config:

1. **raw**: a plain gymnasium loop over the registered env driven by its expert action, on the
   same training routes the collector uses (``TrainingRoutes``), no TorchRL; run before and
   after the collectors (their mean is the reference, their spread shows the machine's drift);
2. **1 worker**: ``collect_task(..., workers=1)`` into a fresh task storage (TorchRL
   ``Collector`` over ``--envs-per-worker`` sub-envs, episode assembly, memmap writes and commits
   included);
3. **2 workers**: the same with ``workers=2`` (``MultiAsyncCollector``, spawn).

For each collector run the round record of the storage gives ``steady_env_steps_per_s`` (env
steps after the first batch over the time after it: the throughput the collection runs at),
``startup_s`` (until the first batch: worker spawn, imports, env construction, the first batch
of steps; a few seconds with spawn workers, paid once per ``collect_task`` call) and
``frames_per_s`` (committed frames over the whole wall time, startup and the dropped partial
episodes at the end included: what a user sees for that many frames). The targets (issue 3,
on 2 cores) are about the steady state: 2 workers >= 1.7x one worker, collector overhead over
the raw loop <= 10%.

Two more loops split the 1-worker overhead (``--no-breakdown`` skips them): **interleaved**,
the raw loop over the same number of envs stepped in turn in one process (what stepping
several envs costs before any TorchRL code runs), and **collector only**, the TorchRL
``Collector`` over the same batched env with no storage behind it.

Usage::

    python benchmarks/collect.py                       # Merge, 12000 frames per collector run
    python benchmarks/collect.py --ability TSign --frames 5000 --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import gymnasium as gym
import torch


def raw_loop(ability: str, frames: int, env_config: dict, envs: int = 1) -> float:
    """Env steps/s of a plain gymnasium loop over ``envs`` envs stepped in turn (no TorchRL)."""
    import dell_rl  # noqa: F401
    from dell_rl.collectors.env_factory import TrainingRoutes
    from dell_rl.envs import env_id

    pool = [TrainingRoutes(gym.make(env_id(ability), config=env_config), ability, i, envs) for i in range(envs)]
    obs = [env.reset()[0] for env in pool]
    n, t0 = 0, time.perf_counter()
    while n < frames:
        for i, env in enumerate(pool):
            o, _, term, trunc, _ = env.step(obs[i]["expert"]["action"])
            obs[i] = env.reset()[0] if term or trunc else o
            n += 1
    return n / (time.perf_counter() - t0)


def collector_only(ability: str, frames: int, envs: int, env_config: dict) -> float:
    """The TorchRL ``Collector`` of a 1-worker collection, its batches dropped: steady steps/s."""
    from dell_rl.collectors import EnvFactory, expert_policy
    from dell_rl.collectors.collect import _make_collector, _shutdown_collector

    collector, schemes = _make_collector([EnvFactory(ability, env_config, envs=envs)], expert_policy(), 200, seed=0)
    it = iter(collector)
    next(it)  # startup
    n, t0 = 0, time.perf_counter()
    for batch in it:
        n += batch.numel()
        if n >= frames:
            break
    rate = n / (time.perf_counter() - t0)
    _shutdown_collector(collector, schemes)
    return rate


def collector_run(ability: str, frames: int, workers: int, envs: int, env_config: dict) -> dict:
    """One ``collect_task`` into a temporary storage: its round record's speed figures."""
    from dell_rl.collectors import collect_task

    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        st = collect_task(ability, frames, d, workers=workers, envs_per_worker=envs, progress=False,
                          env_config=env_config)
        wall = time.perf_counter() - t0
        rec = st.meta["rounds"][-1]
        return {"frames": len(st), "env_steps": rec["env_steps"], "wall_s": wall,
                "frames_per_s": len(st) / wall, "startup_s": rec["startup_s"],
                "steady_env_steps_per_s": rec["steady_env_steps_per_s"]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--ability", default="Merge")
    p.add_argument("--frames", type=int, default=12000, help="frames per collector run")
    p.add_argument("--raw-frames", type=int, default=4000, help="frames per raw loop")
    p.add_argument("--envs-per-worker", type=int, default=8, help="sub-envs per worker (both runs)")
    p.add_argument("--env-config", default="{}", help="env config JSON")
    p.add_argument("--no-breakdown", action="store_true", help="skip the interleaved / collector-only loops")
    p.add_argument("--json", default=None, help="write the results here")
    args = p.parse_args()
    env_config = json.loads(args.env_config)
    torch.set_num_threads(1)
    for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(k, "1")
    envs = args.envs_per_worker
    res = {"ability": args.ability, "frames": args.frames, "cpus": os.cpu_count(), "envs_per_worker": envs}
    raw_before = raw_loop(args.ability, args.raw_frames, env_config)
    if not args.no_breakdown:
        res["interleaved"] = raw_loop(args.ability, args.raw_frames, env_config, envs)
        res["collector_only"] = collector_only(args.ability, args.raw_frames * 2, envs, env_config)
    res["workers_1"] = collector_run(args.ability, args.frames, 1, envs, env_config)
    res["workers_2"] = collector_run(args.ability, args.frames, 2, envs, env_config)
    raw_after = raw_loop(args.ability, args.raw_frames, env_config)
    res["raw"] = {"before": raw_before, "after": raw_after, "mean": (raw_before + raw_after) / 2}
    one, two, raw = res["workers_1"], res["workers_2"], res["raw"]["mean"]
    res["speedup_2_over_1"] = two["steady_env_steps_per_s"] / one["steady_env_steps_per_s"]
    res["overhead_1_over_raw"] = 1 - one["steady_env_steps_per_s"] / raw
    res["speedup_2_over_1_whole_run"] = two["frames_per_s"] / one["frames_per_s"]
    print(f"{args.ability}, {args.frames} frames per collector run, {envs} envs per worker, {res['cpus']} CPUs "
          "(env steps/s; whole run: committed frames/s)")
    print(f"  raw env loop   {raw:8.1f}  (before {raw_before:.1f}, after {raw_after:.1f})")
    if not args.no_breakdown:
        for name, key in (("interleaved  ", "interleaved"), ("collector only", "collector_only")):
            print(f"  {name} {res[key]:8.1f}  ({1 - res[key] / raw:+.1%} vs raw)")
    for name, r in (("1 worker ", one), ("2 workers", two)):
        print(f"  {name}      {r['steady_env_steps_per_s']:8.1f}  startup {r['startup_s']:5.1f} s, "
              f"whole run {r['frames_per_s']:6.1f} frames/s ({r['frames']} frames in {r['wall_s']:.1f} s)")
    print(f"  overhead of 1 worker over raw: {res['overhead_1_over_raw']:+.1%} (target <= 10%)")
    print(f"  2 workers / 1 worker: {res['speedup_2_over_1']:.2f}x steady (target >= 1.7x), "
          f"{res['speedup_2_over_1_whole_run']:.2f}x whole run")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
