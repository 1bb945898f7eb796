"""Intervals of the lifelong metrics over seeds *and* routes (the report's "seeds and routes" table).

A strategy's Table 2 numbers are means over a few seeds with a Student-t interval, which knows
nothing of the routes each seed's SR rests on (three seeds of 50 routes, or of 5, give the same
kind of interval). This module resamples both, from the per-route records every lifelong run
keeps (``RUN_DIR/eval/stage_<i>.json``): each bootstrap replicate draws the strategy's seeds with
replacement and, for every drawn seed, that seed's evaluation routes of each ability with
replacement (the same draw at every stage, since every stage drives the same fixed routes),
recomputes the SR matrix, the stage summaries and from them FR, PFR, FT, BT and the averages
(:func:`~dell_rl.lifelong.metrics.lifelong_metrics`, :func:`~dell_rl.lifelong.metrics.summary`),
and takes their mean over the drawn seeds (an undefined FR / PFR of a draw is left out, as in the
tables). The interval is the percentile interval of the replicates.

Example:
    >>> import numpy as np
    >>> from dell_rl.study.route_bootstrap import replicate_metrics
    >>> success = np.array([[1, 1, 0, 0], [1, 0, 1, 1]], bool)  # [stage, route]
    >>> ds = success * 100.0
    >>> reps = replicate_metrics([(success, ds, np.array([0, 0, 1, 1]))], n_boot=200)
    >>> sorted(reps), reps["FT"].shape
    (['BT', 'FR', 'FT', 'PFR', 'avg_driving_score', 'avg_multi_ability_success_rate', 'avg_success_rate'], (200,))
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from dell_rl.lifelong.metrics import lifelong_metrics, summary

__all__ = ["METRICS", "run_routes", "replicate_metrics"]

#: the metrics the replicates carry (Table 2's columns)
METRICS = ("FR", "PFR", "FT", "BT", "avg_driving_score", "avg_success_rate", "avg_multi_ability_success_rate")


def run_routes(results: Mapping) -> tuple[np.ndarray, np.ndarray, np.ndarray] | str:
    """``(success [stages, routes], driving_score [stages, routes], ability [routes])`` of a
    lifelong run from its ``eval/stage_<i>.json`` files (abilities as indices into
    ``results["abilities"]``), or a sentence saying why they cannot be used."""
    run_dir = results.get("run_dir")
    stages = results.get("stages") or []
    abilities = list(results.get("abilities") or [])
    if run_dir is None:
        return "no run directory (results given as a dict)"
    if len(results.get("sr_matrix") or []) != len(abilities) or len(stages) != len(abilities):
        return "not one evaluation per task (a joint run)"
    success, ds, keys = [], [], None
    for i in range(len(stages)):
        path = Path(run_dir) / "eval" / f"stage_{i}.json"
        try:
            routes = json.loads(path.read_text())["routes"]
            here = [(r["ability"], int(r["index"])) for r in routes]
            ok = [bool(r["success"]) for r in routes]
            score = [float(r["driving_score"]) for r in routes]
        except (OSError, ValueError, KeyError, TypeError):
            return f"{path} is missing or unreadable"
        if keys is None:
            keys = here
        elif here != keys:
            return f"{path} holds other routes than stage 0"
        success.append(ok)
        ds.append(score)
    covered = {a for a, _ in keys}
    if covered != set(abilities):
        return f"stage routes cover {sorted(covered)}, the run learned {abilities}"
    ability = np.array([abilities.index(a) for a, _ in keys])
    return np.array(success, dtype=bool), np.array(ds, dtype=np.float64), ability


def _metrics(success: np.ndarray, ds: np.ndarray, ability: np.ndarray, n_abilities: int) -> dict:
    """The lifelong metrics of one run's (resampled) route outcomes."""
    sr = np.stack([100.0 * success[:, ability == a].mean(1) for a in range(n_abilities)], 1)
    stages = [{"driving_score": float(ds[i].mean()), "success_rate": 100.0 * float(success[i].mean()),
               "multi_ability_success_rate": float(sr[i].mean())} for i in range(sr.shape[0])]
    return {**lifelong_metrics(sr), **summary(stages)}


def replicate_metrics(runs: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], n_boot: int = 1000,
                      seed: int = 0) -> dict[str, np.ndarray]:
    """Bootstrap replicates (seeds, then routes within each ability of every seed) of every
    metric of :data:`METRICS`: ``{metric: [n_boot]}`` (``nan`` where every drawn seed's FR / PFR
    is undefined). ``runs`` holds :func:`run_routes` triples, one per seed."""
    if not runs:
        raise ValueError("replicate_metrics needs at least one run")
    if isinstance(n_boot, bool) or not isinstance(n_boot, int) or n_boot < 1:
        raise ValueError(f"n_boot must be an integer >= 1, got {n_boot!r}")
    rng = np.random.default_rng(seed)
    n_abilities = int(max(int(a.max()) for _, _, a in runs)) + 1
    by_ability = [[np.flatnonzero(a == k) for k in range(n_abilities)] for _, _, a in runs]
    out = {m: np.full(n_boot, np.nan) for m in METRICS}
    for b in range(n_boot):
        drawn = {m: [] for m in METRICS}
        for s in rng.integers(0, len(runs), size=len(runs)):
            success, ds, ability = runs[s]
            rows = np.concatenate([idx[rng.integers(0, idx.size, size=idx.size)] for idx in by_ability[s]])
            values = _metrics(success[:, rows], ds[:, rows], ability[rows], n_abilities)
            for m in METRICS:
                if values[m] is not None:
                    drawn[m].append(values[m])
        for m in METRICS:
            if drawn[m]:
                out[m][b] = float(np.mean(drawn[m]))
    return out
