"""DPMM speed and quality against sklearn's BayesianGaussianMixture, in the same run.

Cases (the issue's acceptance sizes):

* ``traj20``: 20-d trajectory families, 20k points, one fit. Target: ARI >= 0.69, ARI >=
  sklearn's, wall time <= 1/3 of sklearn's.
* ``hd2816``: 2816-d, 30 well-separated clusters, 10k points. Target: ARI >= 0.95 in <= 60 s
  (on 2 CPU cores).
* ``lifelong``: the lifelong suite of :data:`dell_rl.dpmm.synthetic.LIFELONG_CASES` at a
  held-out seed (default 5, never used while tuning; ``benchmarks/dpmm_sweep.py`` tunes on
  seeds 0 and 2), default arguments, ``max_components=64``, no old data kept. Target per
  case: >= 90 % of the families kept, ARI on fresh points of all seen families >= 0.6,
  K <= 3 x families.

Usage::

    python benchmarks/dpmm.py                 # all cases
    python benchmarks/dpmm.py --cases traj20 --json out.json
    python benchmarks/dpmm.py --threads 2 --no-sklearn
"""

from __future__ import annotations

import argparse
import json
import time
import warnings

import torch
from sklearn.metrics import adjusted_rand_score

from dell_rl.dpmm import DPMM
from dell_rl.dpmm.synthetic import (
    LIFELONG_CASES,
    lifelong_case,
    run_lifelong,
    separated_clusters,
    trajectory_families,
)


def _ari(a, b) -> float:
    return float(adjusted_rand_score(a.cpu().numpy(), b.cpu().numpy()))


def _sklearn(x: torch.Tensor, y: torch.Tensor, n_components: int, max_iter: int) -> dict:
    from contextlib import nullcontext

    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import BayesianGaussianMixture

    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover
        threadpool_limits = None
    limit = (threadpool_limits(limits=torch.get_num_threads()) if threadpool_limits
             else nullcontext())
    t0 = time.perf_counter()
    with warnings.catch_warnings(), limit:
        warnings.simplefilter("ignore", ConvergenceWarning)
        bg = BayesianGaussianMixture(
            n_components=n_components, weight_concentration_prior_type="dirichlet_process",
            covariance_type="diag", random_state=0, max_iter=max_iter,
        ).fit(x.numpy())
    dt = time.perf_counter() - t0
    p = torch.from_numpy(bg.predict(x.numpy()))
    return {"time_s": dt, "ari": _ari(y, p), "k": int(p.unique().numel()),
            "converged": bool(bg.converged_)}


def _ours(x, y, dim, device, **kw) -> dict:
    t0 = time.perf_counter()
    m = DPMM(dim=dim, device=device, **kw).fit(x.to(device))
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    dt = time.perf_counter() - t0
    p = m.predict(x.to(device))
    return {"time_s": dt, "ari": _ari(y, p), "k": m.n_components, "laps": len(m.elbo_trace),
            "moves": {k: sum(h.kind == k for h in m.history) for k in ("birth", "merge", "delete")}}


def case_traj20(args) -> dict:
    x, y = trajectory_families(20000, seed=0)
    out = {"ours": _ours(x, y, 20, args.device)}
    if not args.no_sklearn:
        out["sklearn"] = _sklearn(x, y, 50, args.sklearn_max_iter)
        out["time_ratio"] = out["ours"]["time_s"] / out["sklearn"]["time_s"]
    out["pass"] = out["ours"]["ari"] >= 0.69 and (
        args.no_sklearn or (out["ours"]["ari"] >= out["sklearn"]["ari"] and out["time_ratio"] <= 1 / 3))
    return out


def case_hd2816(args) -> dict:
    x, y = separated_clusters(10000, dim=2816, k=30, seed=0)
    out = {"ours": _ours(x, y, 2816, args.device)}
    if not args.no_sklearn:
        out["sklearn"] = _sklearn(x, y, 50, args.sklearn_max_iter)
        out["time_ratio"] = out["ours"]["time_s"] / out["sklearn"]["time_s"]
    out["pass"] = out["ours"]["ari"] >= 0.95 and out["ours"]["time_s"] <= 60.0
    return out


def case_lifelong(args) -> dict:
    rows = []
    t0 = time.perf_counter()
    for name in LIFELONG_CASES:
        case = lifelong_case(name, args.lifelong_seed)
        t1 = time.perf_counter()
        r = run_lifelong(case, DPMM(dim=case.dim, max_components=64, device=args.device))
        r.pop("survival")
        r["time_s"] = time.perf_counter() - t1
        r["pass"] = (r["kept"] >= 0.9 * r["families"] and r["ari"] >= 0.6
                     and r["k"] <= 3 * r["families"])
        rows.append(r)
    return {"seed": args.lifelong_seed, "time_s": time.perf_counter() - t0, "cases": rows,
            "pass": all(r["pass"] for r in rows)}


CASES = {"traj20": case_traj20, "hd2816": case_hd2816, "lifelong": case_lifelong}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=None,
                    help="CPU threads for torch, and for sklearn's BLAS (default: torch's)")
    ap.add_argument("--no-sklearn", action="store_true", help="skip the sklearn reference runs")
    ap.add_argument("--sklearn-max-iter", type=int, default=100)
    ap.add_argument("--lifelong-seed", type=int, default=5,
                    help="seed of the lifelong cases (held out from tuning: not 0 or 2)")
    ap.add_argument("--json", default=None, help="write the results to this JSON file")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    results = {"threads": torch.get_num_threads(), "device": args.device}
    for name in args.cases:
        r = CASES[name](args)
        results[name] = r
        if name == "lifelong":
            for c in r["cases"]:
                print(f"[lifelong] {c['case']:10s} seed {c['seed']}: kept {c['kept']}/"
                      f"{c['families']} ARI={c['ari']:.3f} K={c['k']} per task {c['k_per_task']} "
                      f"{c['time_s']:.1f}s pass={c['pass']}")
            print(f"[lifelong] {r['time_s']:.1f}s pass={r['pass']}", flush=True)
            continue
        o = r["ours"]
        line = f"[{name}] ours: {o['time_s']:.2f}s K={o['k']} ARI={o['ari']:.3f} laps={o['laps']}"
        if "sklearn" in r:
            s = r["sklearn"]
            line += (f" | sklearn: {s['time_s']:.2f}s K={s['k']} ARI={s['ari']:.3f}"
                     f" | time ratio ours/sklearn={r['time_ratio']:.3f}")
        print(line + f" pass={r['pass']}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return results


if __name__ == "__main__":
    main()
