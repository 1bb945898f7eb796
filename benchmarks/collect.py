"""Collection speed: frames/s of the raw env loop, the 1-worker and the 2-worker collector.

In one run, on one ability and the same env config:

1. **raw**: a plain gymnasium loop over the registered env driven by its expert action, on the
   same training routes the collector uses (``TrainingRoutes``), no TorchRL;
2. **1 worker**: ``collect_task(..., workers=1)`` into a fresh task storage (TorchRL
   ``Collector``, episode assembly, memmap writes and commits included);
3. **2 workers**: the same with ``workers=2`` (``MultiSyncCollector``, spawn).

Rates count committed frames over the collection's wall time; the collector runs include their
construction (the spawn of 2 workers costs a few seconds), so use ``--frames`` of a few
thousand for steady-state numbers. Targets (issue 3, on 2 cores): 2 workers >= 1.7x one worker,
collector overhead over the raw loop <= 10%.

Usage::

    python benchmarks/collect.py                       # Merge, 3000 frames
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


def raw_loop(ability: str, frames: int, env_config: dict) -> float:
    import dell_rl  # noqa: F401
    from dell_rl.collectors.env_factory import TrainingRoutes
    from dell_rl.envs import env_id

    env = TrainingRoutes(gym.make(env_id(ability), config=env_config), ability)
    n, t0 = 0, time.perf_counter()
    while n < frames:
        obs, _ = env.reset()
        done = False
        while not done:
            obs, _, term, trunc, _ = env.step(obs["expert"]["action"])
            n += 1
            done = term or trunc
    return n / (time.perf_counter() - t0)


def collector_rate(ability: str, frames: int, workers: int, env_config: dict) -> float:
    from dell_rl.collectors import collect_task

    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        st = collect_task(ability, frames, d, workers=workers, progress=False, env_config=env_config)
        return len(st) / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--ability", default="Merge")
    p.add_argument("--frames", type=int, default=3000)
    p.add_argument("--env-config", default="{}", help="env config JSON")
    p.add_argument("--json", default=None, help="write the results here")
    args = p.parse_args()
    env_config = json.loads(args.env_config)
    torch.set_num_threads(1)
    for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(k, "1")
    res = {"ability": args.ability, "frames": args.frames, "cpus": os.cpu_count()}
    res["raw"] = raw_loop(args.ability, args.frames, env_config)
    res["workers_1"] = collector_rate(args.ability, args.frames, 1, env_config)
    res["workers_2"] = collector_rate(args.ability, args.frames, 2, env_config)
    res["speedup_2_over_1"] = res["workers_2"] / res["workers_1"]
    res["overhead_1_over_raw"] = 1 - res["workers_1"] / res["raw"]
    print(f"{args.ability}, {args.frames} frames, {res['cpus']} CPUs")
    print(f"  raw env loop   {res['raw']:8.1f} frames/s")
    print(f"  1 worker       {res['workers_1']:8.1f} frames/s  (overhead {res['overhead_1_over_raw']:+.1%}; target <= 10%)")
    print(f"  2 workers      {res['workers_2']:8.1f} frames/s  ({res['speedup_2_over_1']:.2f}x; target >= 1.7x)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
