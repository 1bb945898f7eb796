"""The paper's lifelong metrics (§4.1): FR, PFR, FT, BT from a success-rate matrix.

``sr[i][j]`` is the success rate (percent, 0–100) on task ``j`` after learning task ``i``; rows
and columns list the tasks in the same (training) order, so the diagonal is "just learned".
With ``N`` tasks and 1-based indices, exactly as printed in the paper:

- Forgetting Ratio (lower is better):
  ``FR = 1/(N-1) Σ_{i=1}^{N-1} (SR_{i,i} − SR_{N,i}) / SR_{i,i}``;
- Process Forgetting Ratio (lower is better), with ``H_{i,j} = max_{k<i} SR_{k,j}`` the best
  success rate on task ``j`` seen before stage ``i``:
  ``PFR = 1/(N-1) Σ_{j=1}^{N-1} ( 1/(N-j) Σ_{i=j+1}^{N} (H_{i,j} − SR_{i,j}) / H_{i,j} )``;
- Forward Transfer (higher is better), the mean success on tasks not learned yet:
  ``FT = 1/(N-1) Σ_{i=1}^{N-1} ( 1/(N-i) Σ_{j=i+1}^{N} SR_{i,j} )``;
- Backward Transfer (higher is better), the mean success on tasks already learned:
  ``BT = 1/(N-1) Σ_{i=2}^{N} ( 1/(i-1) Σ_{j=1}^{i-1} SR_{i,j} )``.

FR and PFR are ratios, reported ×100 (percent) like FT and BT.

**Zero denominators.** A ratio whose denominator is 0 (``SR_{i,i} = 0`` for FR, ``H_{i,j} = 0``
for PFR: the task was never solved, so there is nothing to forget) is left out of its mean;
a PFR inner mean with no ratio left is left out of the outer mean. If every ratio of a
metric is left out, the metric is ``None`` (JSON ``null``). ``FR_terms`` / ``PFR_terms`` say how
many ratios entered (``N-1`` and ``N(N-1)/2`` when none is left out), ``FR_min_denominator`` /
``PFR_min_denominator`` the smallest SR (percent) one of them divided by.

**Small denominators.** The values above are the paper's formulas, kept as they are in
``results.json``. A ratio over a small SR is noise, though: with 5 routes per ability an
ability solved on 1 route right after it was learned (SR 20 %) and on 3 routes at the end gives
``(20 − 60) / 20 = −200 %``. The printed tables (the terminal's and ``report.md``) therefore show
FR / PFR as "—" unless every SR they divide by rests on at least
:data:`MIN_DENOMINATOR_SUCCESSES` successful evaluation routes (:func:`ratio_support`), and say
why with the paper value beside it. With ``k`` successes out of ``n`` routes the relative
standard error of the denominator is ``sqrt((n − k) / (n · k))``: 89 % for 1 of 5, 58 % or less
from 3 successes on, whatever ``n``. A printed FR / PFR can still be negative (the task got
better after it was learned), but each of its ratios lies in ``[1 − 100 / SR, 1]``.

**The paper's printed BT.** Recomputing Table 1 from its own per-ability SR rows (reordered to the
task order EmgBrake, TSign, Merge, Overtake, GiveWay) reproduces the printed FR, PFR and FT to
0.01 (TF++ 44.50 / 40.25 / 41.11, DeLL 33.97 / 29.80 / 42.88), but the BT formula above gives
54.24 (TF++) and 61.99 (DeLL), not the printed 52.83 and 79.63: the paper's printed BT does not
follow from its own Table 1 rows. This module computes BT as the formula is written.

Example:
    >>> from dell_rl.lifelong.metrics import lifelong_metrics, summary
    >>> m = lifelong_metrics([[80.0, 20.0], [40.0, 60.0]])
    >>> m["FR"], m["PFR"], m["FT"], m["BT"], m["FR_terms"]
    (50.0, 50.0, 20.0, 40.0, 1)
    >>> lifelong_metrics([[0.0, 20.0], [0.0, 60.0]])["FR"] is None  # nothing to forget
    True
    >>> summary([{"driving_score": 80.0, "success_rate": 50.0, "multi_ability_success_rate": 40.0},
    ...          {"driving_score": 60.0, "success_rate": 30.0, "multi_ability_success_rate": 20.0}])
    {'avg_driving_score': 70.0, 'avg_success_rate': 40.0, 'avg_multi_ability_success_rate': 30.0}
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

__all__ = ["MIN_DENOMINATOR_SUCCESSES", "SUMMARY_KEYS", "lifelong_metrics", "ratio_support", "summary"]

#: FR / PFR are printed only when every SR they divide by rests on at least this many
#: successful evaluation routes (module docstring, "Small denominators")
MIN_DENOMINATOR_SUCCESSES = 3

#: stage-summary key → key of its mean over stages in :func:`summary`
SUMMARY_KEYS: dict[str, str] = {
    "driving_score": "avg_driving_score",
    "success_rate": "avg_success_rate",
    "multi_ability_success_rate": "avg_multi_ability_success_rate",
}


def _as_sr_matrix(sr) -> np.ndarray:
    """``sr`` as a validated square float64 array (N >= 2, finite, in [0, 100])."""
    try:
        a = np.asarray(sr, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"sr must be an N×N array of numbers (percent); got {sr!r}: {e}") from e
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ValueError(
            f"sr must be a square N×N matrix (rows = after task i, columns = tasks); got shape "
            f"{a.shape}. A 'joint' run has one row and no lifelong metrics."
        )
    if a.shape[0] < 2:
        raise ValueError(f"sr must cover at least 2 tasks to define FR/PFR/FT/BT; got N={a.shape[0]}")
    if not np.all(np.isfinite(a)):
        raise ValueError("sr holds NaN or inf; every success rate must be a finite percent")
    if a.min() < 0.0 or a.max() > 100.0:
        raise ValueError(
            f"sr values must be percents in [0, 100]; got min {a.min()} max {a.max()} "
            "(multiply fractions by 100)"
        )
    return a


def _mean_or_none(values: list[float]) -> float | None:
    """Mean of ``values``, or ``None`` when it is empty."""
    return float(np.mean(values)) if values else None


def _forgetting_ratio(a: np.ndarray) -> tuple[float | None, list[float]]:
    """FR in percent and the denominators of the ratios that entered it."""
    n = a.shape[0]
    dens = [float(a[i, i]) for i in range(n - 1) if a[i, i] > 0.0]
    ratios = [(a[i, i] - a[n - 1, i]) / a[i, i] for i in range(n - 1) if a[i, i] > 0.0]
    fr = _mean_or_none(ratios)
    return (None if fr is None else 100.0 * fr), dens


def _process_forgetting_ratio(a: np.ndarray) -> tuple[float | None, list[float]]:
    """PFR in percent (``H_{i,j} = max_{k<i} SR_{k,j}``) and the denominators that entered it."""
    n = a.shape[0]
    inner, dens = [], []
    for j in range(n - 1):
        ratios = []
        for i in range(j + 1, n):
            h = a[:i, j].max()
            if h > 0.0:
                ratios.append((h - a[i, j]) / h)
                dens.append(float(h))
        if ratios:
            inner.append(float(np.mean(ratios)))
    pfr = _mean_or_none(inner)
    return (None if pfr is None else 100.0 * pfr), dens


def lifelong_metrics(sr) -> dict:
    """FR, PFR, FT, BT (percent) of a success-rate matrix, exactly the paper's formulas.

    Args:
        sr: N×N array-like, ``sr[i][j]`` = success rate (percent) on task ``j`` after learning
            task ``i``; rows and columns in the same task order; N >= 2.

    Returns:
        ``{"FR", "PFR", "FT", "BT", "FR_terms", "PFR_terms", "FR_min_denominator",
        "PFR_min_denominator"}``: the four metrics as floats in percent (FR / PFR ``None`` when
        every ratio had a zero denominator, see the module docstring), how many ratios entered
        FR and PFR, and the smallest SR (percent) one of those ratios divided by (``None``
        without ratios).

    Example:
        >>> from dell_rl.lifelong.metrics import lifelong_metrics
        >>> m = lifelong_metrics([[50, 10, 0], [25, 50, 0], [50, 25, 100]])
        >>> round(m["FR"], 4), round(m["PFR"], 4), m["PFR_terms"], m["FR_min_denominator"]
        (25.0, 37.5, 3, 50.0)
    """
    a = _as_sr_matrix(sr)
    n = a.shape[0]
    fr, fr_dens = _forgetting_ratio(a)
    pfr, pfr_dens = _process_forgetting_ratio(a)
    ft = float(np.mean([a[i, i + 1:].mean() for i in range(n - 1)]))
    bt = float(np.mean([a[i, :i].mean() for i in range(1, n)]))
    return {"FR": fr, "PFR": pfr, "FT": ft, "BT": bt, "FR_terms": len(fr_dens),
            "PFR_terms": len(pfr_dens), "FR_min_denominator": min(fr_dens, default=None),
            "PFR_min_denominator": min(pfr_dens, default=None)}


def ratio_support(metrics: Mapping, key: str, routes_per_ability: int | None) -> tuple[bool, float | None]:
    """Whether ``metrics[key]`` (``"FR"`` or ``"PFR"``) may be printed, and the successful routes
    its smallest denominator rests on.

    Args:
        metrics: one run's :func:`lifelong_metrics` (``FR_min_denominator`` /
            ``PFR_min_denominator`` read; without them nothing is judged).
        key: ``"FR"`` or ``"PFR"``.
        routes_per_ability: evaluation routes per ability of every stage (``None``: unknown,
            nothing is judged).

    Returns:
        ``(printable, successes)``: ``printable`` is False when the smallest denominator rests
        on fewer than :data:`MIN_DENOMINATOR_SUCCESSES` successful routes; ``successes`` is that
        number (``None`` when unknown).

    Example:
        >>> from dell_rl.lifelong.metrics import lifelong_metrics, ratio_support
        >>> m = lifelong_metrics([[20.0, 0.0], [60.0, 40.0]])  # 1 of 5 routes, then 3 of 5
        >>> m["FR"], ratio_support(m, "FR", 5)
        (-200.0, (False, 1.0))
        >>> ratio_support(m, "FR", 50)  # 10 of 50 routes: enough to divide by
        (True, 10.0)
    """
    if key not in ("FR", "PFR"):
        raise ValueError(f"ratio_support judges FR or PFR, got {key!r}")
    den = metrics.get(f"{key}_min_denominator")
    if den is None or metrics.get(key) is None or not routes_per_ability:
        return True, None
    successes = round(float(den) * routes_per_ability / 100.0, 6)
    return successes >= MIN_DENOMINATOR_SUCCESSES, successes


def summary(stages: Sequence[Mapping]) -> dict:
    """Means over stages of the driving score, success rate and multi-ability success rate.

    Args:
        stages: one evaluation summary per stage, each holding ``driving_score``,
            ``success_rate`` and ``multi_ability_success_rate`` (percent).

    Returns:
        ``{"avg_driving_score", "avg_success_rate", "avg_multi_ability_success_rate"}``.

    Example:
        >>> from dell_rl.lifelong.metrics import summary
        >>> summary([{"driving_score": 90, "success_rate": 50, "multi_ability_success_rate": 45}])
        {'avg_driving_score': 90.0, 'avg_success_rate': 50.0, 'avg_multi_ability_success_rate': 45.0}
    """
    if isinstance(stages, Mapping) or not len(stages):
        raise ValueError("summary needs a non-empty list of per-stage evaluation summaries")
    out = {}
    for key, avg_key in SUMMARY_KEYS.items():
        values = []
        for index, stage in enumerate(stages):
            if key not in stage or stage[key] is None:
                raise ValueError(
                    f"stage {index} has no {key!r}; every stage summary needs "
                    f"{sorted(SUMMARY_KEYS)} (percent)"
                )
            values.append(float(stage[key]))
        if not np.all(np.isfinite(values)):
            raise ValueError(f"stage {key!r} values must be finite; got {values}")
        out[avg_key] = float(np.mean(values))
    return out
