"""Synthetic data shared by the DPMM tests and benchmarks.

* :func:`trajectory_families`: 20-d "expert trajectories" (10 future waypoints x (x, y), ego
  frame, 0.5 s apart) from 10 manoeuvre families that vary continuously inside a family
  (speed, deceleration, curvature, timing: normally distributed parameters), with waypoint
  noise and a small heading error.
* :func:`separated_clusters`: well-separated Gaussian clusters in high dimension (the
  2816 = 11 x 256 feature space of the paper).
* :func:`family_survival`: which families survive a clustering (>= ``threshold`` of their
  points in components they dominate).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "FAMILIES",
    "TASK_FAMILIES",
    "family_survival",
    "separated_clusters",
    "trajectory_families",
]

FAMILIES = (
    "straight_slow",
    "straight_cruise",
    "straight_fast",
    "accelerate",
    "brake",
    "emergency_brake",
    "lane_change_left",
    "lane_change_right",
    "turn_left",
    "turn_right",
)

# Two new families per task, five tasks (used by the lifelong tests and benchmark).
TASK_FAMILIES = (
    ("straight_cruise", "lane_change_left"),
    ("brake", "turn_right"),
    ("straight_fast", "lane_change_right"),
    ("emergency_brake", "turn_left"),
    ("straight_slow", "accelerate"),
)

_T = torch.arange(1, 11, dtype=torch.float64) * 0.5  # 10 waypoints, 0.5 s apart


def _u(n: int, lo: float, hi: float, g: torch.Generator) -> Tensor:
    """A manoeuvre parameter: normal with 95% of its mass in ``[lo, hi]``, clipped at 3 sd."""
    mid, sd = 0.5 * (lo + hi), 0.25 * (hi - lo)
    z = torch.randn(n, 1, generator=g, dtype=torch.float64).clamp(-3.0, 3.0)
    return mid + sd * z


def _family(name: str, n: int, g: torch.Generator) -> tuple[Tensor, Tensor]:
    t = _T[None, :]
    zero = torch.zeros(n, 10, dtype=torch.float64)
    if name in ("straight_slow", "straight_cruise", "straight_fast"):
        lo, hi = {"straight_slow": (3.0, 6.0), "straight_cruise": (10.0, 14.0),
                  "straight_fast": (20.0, 26.0)}[name]
        return _u(n, lo, hi, g) * t, zero
    if name == "accelerate":
        v0, a = _u(n, 5.0, 10.0, g), _u(n, 1.5, 2.5, g)
        return v0 * t + 0.5 * a * t**2, zero
    if name in ("brake", "emergency_brake"):
        v0 = _u(n, 10.0, 16.0, g)
        dec = _u(n, 1.5, 2.5, g) if name == "brake" else _u(n, 5.0, 7.0, g)
        ts = torch.minimum(t, v0 / dec)
        return v0 * ts - 0.5 * dec * ts**2, zero
    if name in ("lane_change_left", "lane_change_right"):
        v = _u(n, 10.0, 20.0, g)
        width, dur, start = _u(n, 3.2, 3.8, g), _u(n, 3.0, 4.0, g), _u(n, 0.0, 0.5, g)
        p = ((t - start) / dur).clamp(0.0, 1.0)
        y = width * (3 * p**2 - 2 * p**3)
        return v * t, y if name == "lane_change_left" else -y
    if name in ("turn_left", "turn_right"):
        v, w = _u(n, 4.0, 7.0, g), _u(n, 0.25, 0.4, g)
        x = (v / w) * torch.sin(w * t)
        y = (v / w) * (1 - torch.cos(w * t))
        return x, y if name == "turn_left" else -y
    raise ValueError(f"unknown trajectory family {name!r}; known: {', '.join(FAMILIES)}")


def trajectory_families(
    n: int, families: tuple[str, ...] | list[str] = FAMILIES, seed: int = 0, noise: float = 0.5,
    heading_deg: float = 1.0,
) -> tuple[Tensor, Tensor]:
    """``n`` trajectories split evenly over ``families``: ``(x float32 [n, 20], label int64 [n])``.

    Labels index :data:`FAMILIES` (not ``families``), so data of several tasks share labels.
    Columns are ``x1, y1, x2, y2, ...`` (ego frame, metres).

    >>> x, y = trajectory_families(100, seed=0)
    >>> tuple(x.shape), int(y.max())
    ((100, 20), 9)
    """
    g = torch.Generator().manual_seed(int(seed))
    fams = list(families)
    counts = [n // len(fams) + (1 if i < n % len(fams) else 0) for i in range(len(fams))]
    xs, labels = [], []
    for name, c in zip(fams, counts, strict=True):
        px, py = _family(name, c, g)
        th = math.radians(heading_deg) * torch.randn(c, 1, generator=g, dtype=torch.float64)
        rx = torch.cos(th) * px - torch.sin(th) * py
        ry = torch.sin(th) * px + torch.cos(th) * py
        xy = torch.stack([rx, ry], 2).reshape(c, 20)
        xy = xy + noise * torch.randn(c, 20, generator=g, dtype=torch.float64)
        xs.append(xy)
        labels.append(torch.full((c,), FAMILIES.index(name), dtype=torch.int64))
    x, y = torch.cat(xs), torch.cat(labels)
    perm = torch.randperm(n, generator=g)
    return x[perm].float(), y[perm]


def separated_clusters(
    n: int, dim: int = 2816, k: int = 30, seed: int = 0, separation: float = 30.0,
) -> tuple[Tensor, Tensor]:
    """``n`` points from ``k`` Gaussian clusters in ``dim`` dimensions: ``(x float32, label)``.

    Centres are random with pairwise distance about ``separation`` within-cluster standard
    deviations; each cluster has its own per-dimension scales (0.5-1.5) and size (+-50%).

    >>> x, y = separated_clusters(300, dim=64, k=5)
    >>> tuple(x.shape), int(y.unique().numel())
    ((300, 64), 5)
    """
    g = torch.Generator().manual_seed(int(seed))
    centers = torch.randn(k, dim, generator=g) * (separation / math.sqrt(2 * dim))
    scales = 0.5 + torch.rand(k, dim, generator=g)
    w = 0.5 + torch.rand(k, generator=g)
    labels = torch.multinomial(w / w.sum(), n, replacement=True, generator=g)
    labels[:k] = torch.arange(k)
    x = centers[labels] + scales[labels] * torch.randn(n, dim, generator=g)
    perm = torch.randperm(n, generator=g)
    return x[perm], labels[perm]


def family_survival(labels: Tensor, pred: Tensor, threshold: float = 0.8) -> dict[int, float]:
    """Per family: the share of its points in predicted components that it dominates.

    A component is dominated by the family with most of its points. A family "survives" when
    its share is ``>= threshold``; the returned dict maps family label -> share.

    >>> import torch
    >>> family_survival(torch.tensor([0, 0, 1, 1]), torch.tensor([5, 5, 5, 7]))
    {0: 1.0, 1: 0.5}
    """
    labels, pred = labels.cpu(), pred.cpu()
    fam = labels.unique()
    comp = pred.unique()
    table = torch.zeros(comp.numel(), fam.numel())
    ci = torch.searchsorted(comp, pred)
    fi = torch.searchsorted(fam, labels)
    table.index_put_((ci, fi), torch.ones(labels.numel()), accumulate=True)
    owner = table.argmax(1)
    out = {}
    for j, f in enumerate(fam.tolist()):
        mine = table[owner == j, j].sum()
        out[f] = float(mine / table[:, j].sum())
    return out
