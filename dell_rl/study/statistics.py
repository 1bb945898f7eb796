"""Means over seeds with Student-t confidence intervals, and a bootstrap over seeds and routes.

A study runs each strategy with a few seeds; the report gives every number as
``mean ± half_width`` where ``half_width = t_{(1+c)/2, n-1} · s / √n`` (``s`` the sample
standard deviation, ``n`` the number of seeds, ``c`` the confidence). With three seeds the
t-interval knows nothing of how many routes each seed's number rests on;
:func:`seed_route_bootstrap` resamples both (seeds, then routes within each seed), so one
seed's 50 routes still give an interval.

Example:
    >>> from dell_rl.study.statistics import mean_ci, format_mean_ci
    >>> mean, half = mean_ci([1.0, 2.0, 3.0])
    >>> mean, round(half, 3)
    (2.0, 2.484)
    >>> format_mean_ci([1.0, 2.0, None, 3.0])
    '2.00 ± 2.48'
    >>> format_mean_ci([44.5]), format_mean_ci([None])
    ('44.50', '—')
    >>> mean, lo, hi = seed_route_bootstrap([[1, 1, 0, 1], [1, 0, 0, 1]])
    >>> mean, lo <= mean <= hi
    (0.625, True)
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
from scipy import stats

__all__ = ["mean_ci", "format_mean_ci", "percentile_interval", "seed_route_bootstrap", "seed_route_replicates",
           "MISSING"]

#: how a value that does not exist (no seeds, metric undefined) is printed
MISSING = "—"


def _present(values: Iterable[float | None]) -> np.ndarray:
    """The non-``None`` entries of ``values`` as floats (all must be finite)."""
    if isinstance(values, (str, bytes)):
        raise ValueError(f"values must be a sequence of numbers, got the string {values!r}")
    kept = [float(v) for v in values if v is not None]
    bad = [v for v in kept if not math.isfinite(v)]
    if bad:
        raise ValueError(f"values must be finite numbers (use None for a missing value); got {bad}")
    return np.asarray(kept, dtype=np.float64)


def mean_ci(values: Iterable[float | None], confidence: float = 0.95) -> tuple[float, float]:
    """Mean and Student-t confidence half-width of ``values`` (``None`` entries skipped).

    Args:
        values: numbers, one per seed; ``None`` (a metric that is undefined for that seed)
            is skipped.
        confidence: two-sided confidence level in (0, 1).

    Returns:
        ``(mean, half_width)``. With one value the half-width is ``nan`` (a spread is not
        defined from one sample); with no value both are ``nan``. Identical values give 0.

    Example:
        >>> from dell_rl.study.statistics import mean_ci
        >>> mean_ci([5.0, 5.0])
        (5.0, 0.0)
        >>> mean_ci([7.0])
        (7.0, nan)
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), e.g. 0.95; got {confidence}")
    a = _present(values)
    n = a.size
    if n == 0:
        return math.nan, math.nan
    mean = float(a.mean())
    if n == 1:
        return mean, math.nan
    sd = float(a.std(ddof=1))
    if sd == 0.0:
        return mean, 0.0
    t = float(stats.t.ppf(0.5 + confidence / 2.0, df=n - 1))
    return mean, t * sd / math.sqrt(n)


def format_mean_ci(values: Iterable[float | None], digits: int = 2, prefix: str = "",
                   suffix: str = "", confidence: float = 0.95) -> str:
    """``"mean ± half_width"`` (just ``"mean"`` for one value, :data:`MISSING` for none).

    Example:
        >>> from dell_rl.study.statistics import format_mean_ci
        >>> format_mean_ci([1.3, 1.4], prefix="×")
        '×1.35 ± 0.64'
    """
    mean, half = mean_ci(values, confidence)
    if math.isnan(mean):
        return MISSING
    text = f"{prefix}{mean:.{digits}f}{suffix}"
    if not math.isnan(half):
        text += f" ± {half:.{digits}f}{suffix}"
    return text


def seed_route_replicates(groups, n_boot: int = 4000, seed: int = 0) -> np.ndarray:
    """``n_boot`` two-stage bootstrap replicates of the mean of per-seed means of ``groups``.

    Each replicate draws as many seeds as there are, with replacement, and for every draw as
    many of that seed's values (routes), with replacement; its statistic is the mean over the
    drawn seeds of their resampled means. Two models' replicates drawn apart give the interval
    of a difference (``np.quantile(a - b, ...)``).

    Example:
        >>> from dell_rl.study.statistics import seed_route_replicates
        >>> seed_route_replicates([[2.0, 2.0], [2.0]], n_boot=3).tolist()
        [2.0, 2.0, 2.0]
    """
    if isinstance(n_boot, bool) or not isinstance(n_boot, int) or n_boot < 1:
        raise ValueError(f"n_boot must be an integer >= 1, got {n_boot!r}")
    arrays = [_present(g) for g in groups]
    if not arrays or any(a.size == 0 for a in arrays):
        raise ValueError("a seed-and-route bootstrap needs at least one seed, each with at least one value")
    rng = np.random.default_rng(seed)
    n_seeds = len(arrays)
    picks = rng.integers(0, n_seeds, size=(n_boot, n_seeds))
    drawn = np.empty((n_boot, n_seeds))
    for j in range(n_seeds):
        for g, a in enumerate(arrays):
            rows = np.flatnonzero(picks[:, j] == g)
            if rows.size:
                drawn[rows, j] = a[rng.integers(0, a.size, size=(rows.size, a.size))].mean(1)
    return drawn.mean(1)


def percentile_interval(replicates, confidence: float = 0.95) -> tuple[float, float]:
    """The two-sided percentile interval of bootstrap ``replicates`` at ``confidence``."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), e.g. 0.95; got {confidence}")
    tail = (1.0 - confidence) / 2.0
    low, high = np.quantile(np.asarray(replicates, dtype=np.float64), [tail, 1.0 - tail])
    return float(low), float(high)


def seed_route_bootstrap(groups, confidence: float = 0.95, n_boot: int = 4000,
                         seed: int = 0) -> tuple[float, float, float]:
    """Mean of the per-seed means of ``groups`` and its two-stage percentile bootstrap interval
    (:func:`seed_route_replicates`); ``groups`` holds one sequence of per-route values per seed
    (0/1 successes, or paired differences of two evaluations of the same routes). Returns
    ``(mean, low, high)``; with one seed the interval covers the routes only.

    Example:
        >>> from dell_rl.study.statistics import seed_route_bootstrap
        >>> seed_route_bootstrap([[1.0, 1.0], [1.0, 1.0, 1.0]])
        (1.0, 1.0, 1.0)
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), e.g. 0.95; got {confidence}")
    replicates = seed_route_replicates(groups, n_boot, seed)
    mean = float(np.mean([_present(g).mean() for g in groups]))
    return (mean, *percentile_interval(replicates, confidence))
