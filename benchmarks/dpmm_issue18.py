"""The reproduction of issue 18: a lifelong DPMM on manoeuvres it was not tuned on.

Five tasks of two manoeuvre families each (10 waypoints 0.5 s apart, 1500 points per family,
noise 0.15 m or 0.05 m), ``fit`` + ``end_task`` per task, then ``predict`` on fresh points of
all ten families (:func:`dell_rl.dpmm.synthetic.run_lifelong`), ``max_components=64``.
Settings: the defaults; the defaults without the feature refit; the moves of the previous
defaults (no valley test, no fresh task component, ``prior_scale=1``) with the prior carried
through the refit, and without it (the bug: ``NormalGammaPrior.affine`` as the identity).

Usage::

    python benchmarks/dpmm_issue18.py
"""

from __future__ import annotations

import time

import torch

from dell_rl.dpmm import DPMM, NormalGammaPrior
from dell_rl.dpmm.synthetic import lifelong_case, run_lifelong

OLD_MOVES = dict(split_valley=None, fresh_task=False, prior_scale=1.0)
SETTINGS = (
    ("defaults", {}, False),
    ("refit_features=False", {"refit_features": False}, False),
    ("previous moves, prior carried", OLD_MOVES, False),
    ("previous moves, prior not carried (the bug)", OLD_MOVES, True),
)


def main() -> list[dict]:
    torch.set_num_threads(1)
    out = []
    print("| case | setting | families kept | ARI | K | K per task | s |")
    print("|---|---|---|---|---|---|---|")
    for name, seed in (("issue18", 0), ("precise", 0)):
        for label, kw, bug in SETTINGS:
            affine = NormalGammaPrior.affine
            if bug:
                NormalGammaPrior.affine = lambda self, a, b: self
            try:
                case = lifelong_case(name, seed)
                t0 = time.perf_counter()
                r = run_lifelong(case, DPMM(dim=20, max_components=64, **kw))
                dt = time.perf_counter() - t0
            finally:
                NormalGammaPrior.affine = affine
            out.append({"setting": label, **r, "time_s": dt})
            print(f"| {name} {seed} | {label} | {r['kept']}/{r['families']} | {r['ari']:.2f} | "
                  f"{r['k']} | {r['k_per_task']} | {dt:.1f} |", flush=True)
    return out


if __name__ == "__main__":
    main()
