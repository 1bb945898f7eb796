"""The DPMM settings sweep behind the lifelong defaults (issue 18), on the tuning cases only.

Each row is one setting; each cell ``case+seed: kept/families ARI K`` is a lifelong run of
:func:`dell_rl.dpmm.synthetic.run_lifelong` (``fit`` + ``end_task`` per task, scored on fresh
points) with ``max_components=64`` (the knowledge spaces' table). A cell passes (no ``!``)
when >= 90 % of the families are kept, ARI >= 0.6 and K <= 3 x families. The held-out
cases (``tests/dpmm/test_lifelong_suite.py``) never enter this sweep.

Usage::

    python benchmarks/dpmm_sweep.py                       # the documented grid
    python benchmarks/dpmm_sweep.py --grid '{"prior_scale": [1, 4]}' --seeds 0
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from dell_rl.dpmm import DPMM
from dell_rl.dpmm.synthetic import lifelong_case, run_lifelong

#: the generators and seeds the defaults were tuned on
TUNING_CASES = ("issue18", "benchmark", "unequal", "features64", "traj64")
TUNING_SEEDS = (0, 2)

#: one-factor-at-a-time around the defaults (each dict: the settings that differ)
GRID = (
    [{}]
    + [{"prior_scale": s} for s in (1.0, 2.0, 6.0, 8.0, 16.0)]
    + [{"split_valley": v} for v in (None, 0.3, 0.6, 0.8)]
    + [{"fresh_task": False}, {"fresh_task": False, "split_valley": None}]
    + [{"gamma0": g} for g in (1.0, 20.0)]
    + [{"nu0": n} for n in (10.0, 100.0)]
    + [{"axis_ties": t} for t in (0.0, 2.0, 3.0)]
    + [{"split_valley": None, "fresh_task": False, "prior_scale": 1.0}]  # the previous defaults
)


def passes(r: dict) -> bool:
    return r["kept"] >= 0.9 * r["families"] and r["ari"] >= 0.6 and r["k"] <= 3 * r["families"]


def run_setting(kw: dict, cases, seeds) -> dict:
    cells = []
    t0 = time.perf_counter()
    for name in cases:
        for seed in seeds:
            case = lifelong_case(name, seed)
            r = run_lifelong(case, DPMM(dim=case.dim, max_components=64, **kw))
            r.pop("survival")
            r["pass"] = passes(r)
            cells.append(r)
    return {"setting": kw, "cells": cells, "passed": sum(c["pass"] for c in cells),
            "time_s": time.perf_counter() - t0}


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grid", default=None, help="JSON dict name -> list of values (a full grid)")
    ap.add_argument("--cases", nargs="+", default=list(TUNING_CASES))
    ap.add_argument("--seeds", nargs="+", type=int, default=list(TUNING_SEEDS))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.grid:
        import itertools

        g = json.loads(args.grid)
        settings = [dict(zip(g, v, strict=True)) for v in itertools.product(*g.values())]
    else:
        settings = GRID
    out = []
    for kw in settings:
        row = run_setting(kw, args.cases, args.seeds)
        out.append(row)
        cells = " ".join(f"{c['case']}{c['seed']}:{c['kept']}/{c['families']} {c['ari']:.2f} "
                         f"{c['k']}{'' if c['pass'] else '!'}" for c in row["cells"])
        print(f"{json.dumps(kw) or '{}'}: {row['passed']}/{len(row['cells'])} pass | {cells} "
              f"| {row['time_s']:.0f}s", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main()
