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
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = [
    "FAMILIES",
    "LIFELONG_CASES",
    "MANOEUVRES",
    "TASK_FAMILIES",
    "LifelongCase",
    "family_survival",
    "gaussian_families",
    "gaussian_points",
    "kinematic_families",
    "kinematic_points",
    "lifelong_case",
    "manifold_families",
    "manifold_points",
    "manoeuvre_families",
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


# ---------------------------------------------------------------------------------------------
# Lifelong cases: several independent generators of task sequences (issue 18)
# ---------------------------------------------------------------------------------------------
#
# A *generator* maps ``(names, counts, seed)`` to labelled points of families; a *case* fixes a
# generator, its options and a task sequence. Generators are independent of each other in how
# families are shaped (hand-written manoeuvres, random kinematic curves, random curved
# manifolds in 64-d), so a setting tuned on one is tried on data it was not tuned on.

#: The manoeuvres of the issue-18 report: 10 families, none of them in :data:`FAMILIES`'s
#: parameter ranges (standing still has no motion at all: its spread is the noise only).
MANOEUVRES = (
    "cruise", "stand_still", "hard_brake", "lane_change_left", "accelerate_from_rest",
    "arc_left", "swerve_left", "lane_change_right", "arc_right", "swerve_right",
)


def _manoeuvre(name: str, n: int, g: torch.Generator) -> tuple[Tensor, Tensor]:
    t = _T[None, :]
    zero = torch.zeros(n, 10, dtype=torch.float64)
    if name == "cruise":
        return _u(n, 10.0, 14.0, g) * t, zero
    if name == "stand_still":
        return zero.clone(), zero
    if name == "hard_brake":
        v0, dec = _u(n, 10.0, 16.0, g), _u(n, 6.0, 8.0, g)
        ts = torch.minimum(t, v0 / dec)
        return v0 * ts - 0.5 * dec * ts**2, zero
    if name == "accelerate_from_rest":
        return 0.5 * _u(n, 1.5, 3.0, g) * t**2, zero
    if name in ("lane_change_left", "lane_change_right"):
        v = _u(n, 10.0, 20.0, g)
        width, dur, start = _u(n, 3.2, 3.8, g), _u(n, 3.0, 4.0, g), _u(n, 0.0, 0.5, g)
        p = ((t - start) / dur).clamp(0.0, 1.0)
        y = width * (3 * p**2 - 2 * p**3)
        return v * t, y if name.endswith("left") else -y
    if name in ("swerve_left", "swerve_right"):  # out and back within the horizon
        v, amp, dur = _u(n, 8.0, 14.0, g), _u(n, 1.0, 2.0, g), _u(n, 2.5, 4.0, g)
        y = amp * torch.sin(math.pi * (t / dur).clamp(0.0, 1.0))
        return v * t, y if name.endswith("left") else -y
    if name in ("arc_left", "arc_right"):
        v, w = _u(n, 5.0, 8.0, g), _u(n, 0.2, 0.35, g)
        x, y = (v / w) * torch.sin(w * t), (v / w) * (1 - torch.cos(w * t))
        return x, y if name.endswith("left") else -y
    raise ValueError(f"unknown manoeuvre {name!r}; known: {', '.join(MANOEUVRES)}")


def manoeuvre_families(
    counts: dict[str, int], seed: int, noise: float = 0.15,
) -> tuple[Tensor, Tensor]:
    """Points of :data:`MANOEUVRES` (20-d, metres), ``counts[name]`` each, waypoint noise ``noise``.

    Labels index :data:`MANOEUVRES`. No heading error: a family without motion stays a blob
    of size ``noise``.

    >>> x, y = manoeuvre_families({"cruise": 3, "stand_still": 2}, seed=0)
    >>> tuple(x.shape), y.tolist().count(1)
    ((5, 20), 2)
    """
    g = torch.Generator().manual_seed(int(seed))
    xs, ys = [], []
    for name, c in counts.items():
        px, py = _manoeuvre(name, int(c), g)
        xy = torch.stack([px, py], 2).reshape(int(c), 20)
        xs.append(xy + noise * torch.randn(int(c), 20, generator=g, dtype=torch.float64))
        ys.append(torch.full((int(c),), MANOEUVRES.index(name), dtype=torch.int64))
    return _shuffle(torch.cat(xs), torch.cat(ys), g)


def _shuffle(x: Tensor, y: Tensor, g: torch.Generator) -> tuple[Tensor, Tensor]:
    perm = torch.randperm(x.shape[0], generator=g)
    return x[perm].float(), y[perm]


def kinematic_families(
    n_families: int, family_seed: int, waypoints: int = 10, dt: float = 0.5,
) -> list[dict[str, float]]:
    """Random kinematic families: centre and spread of speed, acceleration and curvature.

    A family is a speed ``v0`` (0-25 m/s), an acceleration ``acc`` (-4..3 m/s^2) and a
    curvature ``c0 + c1 t`` (|c| <= 0.12 1/m); members draw each parameter from a normal
    around the family's centre (spreads a tenth of the ranges). Families are drawn one by one
    and kept only when their mean path is at least 2.5 m (RMS over waypoints) from every
    family kept so far, so ``family_seed`` fixes a set of distinct shapes.

    >>> fams = kinematic_families(4, family_seed=0)
    >>> len(fams), sorted(fams[0])
    (4, ['acc', 'c0', 'c1', 'v0'])
    """
    g = torch.Generator().manual_seed(10_000 + int(family_seed))
    lo = torch.tensor([0.0, -4.0, -0.12, -0.04], dtype=torch.float64)
    hi = torch.tensor([25.0, 3.0, 0.12, 0.04], dtype=torch.float64)
    kept: list[Tensor] = []
    paths: list[Tensor] = []
    for _ in range(10_000):
        if len(kept) == n_families:
            break
        p = lo + (hi - lo) * torch.rand(4, generator=g, dtype=torch.float64)
        path = _kinematic_paths(p[None], waypoints, dt)[0]
        if all(float(((path - q) ** 2).sum(1).mean().sqrt()) >= 2.5 for q in paths):
            kept.append(p)
            paths.append(path)
    if len(kept) < n_families:
        raise ValueError(f"could not draw {n_families} distinct kinematic families")
    return [dict(zip(("v0", "acc", "c0", "c1"), p.tolist(), strict=True)) for p in kept]


def _kinematic_paths(p: Tensor, waypoints: int, dt: float, substeps: int = 5) -> Tensor:
    """Integrate ``[n, 4]`` parameters (v0, acc, c0, c1) into paths ``[n, waypoints, 2]``."""
    n = p.shape[0]
    h = dt / substeps
    v, acc, c0, c1 = (p[:, i] for i in range(4))
    x = torch.zeros(n, dtype=torch.float64)
    y, th = torch.zeros_like(x), torch.zeros_like(x)
    speed = v.clone()
    out = []
    t = 0.0
    for _ in range(waypoints):
        for _ in range(substeps):
            step = speed * h
            th = th + (c0 + c1 * t) * step
            x, y = x + step * torch.cos(th), y + step * torch.sin(th)
            speed = (speed + acc * h).clamp_min(0.0)
            t += h
        out.append(torch.stack([x, y], 1))
    return torch.stack(out, 1)


def kinematic_points(
    families: list[dict[str, float]], counts: dict[int, int], seed: int, noise: float = 0.3,
    waypoints: int = 10, dt: float = 0.5,
) -> tuple[Tensor, Tensor]:
    """``counts[f]`` members of family ``families[f]``: ``(x [n, 2 * waypoints], label [n])``.

    ``noise`` is the waypoint noise in metres (a scalar, or one value per family index).

    >>> fams = kinematic_families(3, family_seed=0)
    >>> x, y = kinematic_points(fams, {0: 4, 2: 6}, seed=0)
    >>> tuple(x.shape), sorted(set(y.tolist()))
    ((10, 20), [0, 2])
    """
    g = torch.Generator().manual_seed(int(seed))
    spread = torch.tensor([2.5, 0.7, 0.024, 0.008], dtype=torch.float64) * 0.4
    xs, ys = [], []
    for f, c in counts.items():
        c = int(c)
        centre = torch.tensor([families[f][k] for k in ("v0", "acc", "c0", "c1")],
                              dtype=torch.float64)
        p = centre + spread * torch.randn(c, 4, generator=g, dtype=torch.float64).clamp(-3, 3)
        p[:, 0] = p[:, 0].clamp_min(0.0)
        path = _kinematic_paths(p, waypoints, dt).reshape(c, 2 * waypoints)
        s = noise if isinstance(noise, (int, float)) else noise[f]
        xs.append(path + float(s) * torch.randn(c, 2 * waypoints, generator=g, dtype=torch.float64))
        ys.append(torch.full((c,), int(f), dtype=torch.int64))
    return _shuffle(torch.cat(xs), torch.cat(ys), g)


def manifold_families(n_families: int, dim: int, family_seed: int) -> list[dict[str, Tensor]]:
    """Random curved 2-d manifolds in ``dim`` dimensions, one per family ("network features").

    A member is ``c_f + tanh(u @ W1_f + b1_f) @ W2_f`` with a latent ``u ~ N(0, I_2)``, a
    random centre ``c_f`` (pairwise distances about 12) and random weights: elongated,
    curved, correlated clusters with no axis-aligned structure. ``W1`` is small enough
    (entries of sd 0.5) that the hidden units rarely saturate: a saturated ``tanh`` would
    fold one family into separate blobs at the corners of the hidden cube.

    >>> fams = manifold_families(3, 16, family_seed=0)
    >>> len(fams), tuple(fams[0]["w2"].shape)
    (3, (8, 16))
    """
    g = torch.Generator().manual_seed(20_000 + int(family_seed))
    out = []
    for _ in range(n_families):
        out.append({
            "centre": torch.randn(dim, generator=g, dtype=torch.float64) * (12.0 / math.sqrt(2 * dim)),
            "w1": torch.randn(2, 8, generator=g, dtype=torch.float64) * 0.5,
            "b1": torch.randn(8, generator=g, dtype=torch.float64) * 0.5,
            "w2": torch.randn(8, dim, generator=g, dtype=torch.float64) * (3.0 / math.sqrt(8)),
        })
    return out


def manifold_points(
    families: list[dict[str, Tensor]], counts: dict[int, int], seed: int, noise: float = 0.1,
) -> tuple[Tensor, Tensor]:
    """``counts[f]`` members of manifold family ``f`` plus isotropic noise ``noise``.

    >>> fams = manifold_families(2, 8, family_seed=0)
    >>> x, y = manifold_points(fams, {0: 3, 1: 2}, seed=0)
    >>> tuple(x.shape)
    (5, 8)
    """
    g = torch.Generator().manual_seed(int(seed))
    xs, ys = [], []
    for f, c in counts.items():
        c, fam = int(c), families[f]
        u = torch.randn(c, 2, generator=g, dtype=torch.float64)
        h = torch.tanh(u @ fam["w1"] + fam["b1"]) @ fam["w2"] + fam["centre"]
        d = h.shape[1]
        xs.append(h + noise * torch.randn(c, d, generator=g, dtype=torch.float64))
        ys.append(torch.full((c,), int(f), dtype=torch.int64))
    return _shuffle(torch.cat(xs), torch.cat(ys), g)


def gaussian_families(n_families: int, dim: int, family_seed: int,
                      separation: float = 12.0) -> list[dict[str, Tensor]]:
    """Random correlated Gaussians: a random rotation and spread (sd 0.2-1.7) per family.

    Centres are random with pairwise distances about ``separation``.

    >>> fams = gaussian_families(3, 8, family_seed=0)
    >>> tuple(fams[0]["root"].shape)
    (8, 8)
    """
    g = torch.Generator().manual_seed(50_000 + int(family_seed))
    out = []
    for _ in range(n_families):
        q, _ = torch.linalg.qr(torch.randn(dim, dim, generator=g, dtype=torch.float64))
        sd = 0.2 + 1.5 * torch.rand(dim, generator=g, dtype=torch.float64)
        centre = torch.randn(dim, generator=g, dtype=torch.float64) * (separation / math.sqrt(2 * dim))
        out.append({"centre": centre, "root": sd[:, None] * q.T})
    return out


def gaussian_points(families: list[dict[str, Tensor]], counts: dict[int, int], seed: int,
                    ) -> tuple[Tensor, Tensor]:
    """``counts[f]`` points of Gaussian family ``f`` (:func:`gaussian_families`).

    >>> x, y = gaussian_points(gaussian_families(2, 4, 0), {0: 3, 1: 2}, seed=0)
    >>> tuple(x.shape)
    (5, 4)
    """
    g = torch.Generator().manual_seed(int(seed))
    xs, ys = [], []
    for f, c in counts.items():
        fam = families[f]
        e = torch.randn(int(c), fam["root"].shape[0], generator=g, dtype=torch.float64)
        xs.append(fam["centre"] + e @ fam["root"])
        ys.append(torch.full((int(c),), int(f), dtype=torch.int64))
    return _shuffle(torch.cat(xs), torch.cat(ys), g)


@dataclass(frozen=True)
class LifelongCase:
    """A task sequence from one generator: ``tasks[i]`` maps family label -> points in task ``i``.

    :meth:`task` draws a task's points, :meth:`fresh` new points of every family seen, in the
    sequence's proportions (for scoring after the last task). Labels are family labels of the
    generator, so a revisited family keeps its label.
    """

    name: str
    dim: int
    tasks: tuple[dict, ...]
    sampler: Callable[[dict, int], tuple[Tensor, Tensor]]
    seed: int = 0
    doc: str = ""

    @property
    def n_families(self) -> int:
        return len({f for t in self.tasks for f in t})

    def task(self, i: int) -> tuple[Tensor, Tensor]:
        return self.sampler(self.tasks[i], 1000 * self.seed + i)

    def fresh(self, fraction: float = 0.2) -> tuple[Tensor, Tensor]:
        total: dict = {}
        for t in self.tasks:
            for f, c in t.items():
                total[f] = total.get(f, 0) + c
        counts = {f: max(20, round(fraction * c)) for f, c in total.items()}
        return self.sampler(counts, 1000 * self.seed + 999)


def _pairs(labels, count) -> tuple[dict, ...]:
    labels = list(labels)
    return tuple({labels[i]: count, labels[i + 1]: count} for i in range(0, len(labels), 2))


def _case_issue18(seed: int) -> LifelongCase:
    return LifelongCase(
        "issue18", 20, _pairs(MANOEUVRES, 1500),
        lambda c, s: manoeuvre_families(c, s, noise=0.15), seed,
        "the issue-18 report: manoeuvres, 2 per task, 1500 each, noise 0.15 m, standing still first")


def _case_precise(seed: int) -> LifelongCase:
    g = torch.Generator().manual_seed(30_000 + seed)
    order = [MANOEUVRES[i] for i in torch.randperm(10, generator=g).tolist()]
    return LifelongCase(
        "precise", 20, _pairs(order, 1500), lambda c, s: manoeuvre_families(c, s, noise=0.05),
        seed, "manoeuvres in a seeded order, noise 0.05 m (standing still is a near-point)")


def _case_revisit(seed: int) -> LifelongCase:
    m = MANOEUVRES
    tasks = ({m[0]: 1200, m[1]: 1200}, {m[2]: 1200, m[3]: 1200, m[1]: 600},
             {m[4]: 1200, m[5]: 1200}, {m[6]: 1200, m[7]: 1200, m[3]: 600},
             {m[8]: 1200, m[9]: 1200, m[0]: 600})
    return LifelongCase("revisit", 20, tasks, lambda c, s: manoeuvre_families(c, s, noise=0.3),
                        seed, "manoeuvres, noise 0.3 m, tasks 2-5 revisit a family of an earlier task")


def _case_noisy(seed: int) -> LifelongCase:
    fams = kinematic_families(10, seed)
    return LifelongCase("noisy", 20, _pairs(range(10), 1500),
                        lambda c, s: kinematic_points(fams, c, s, noise=1.0), seed,
                        "random kinematic families, noise 1 m")


def _case_unequal(seed: int) -> LifelongCase:
    fams = kinematic_families(10, seed + 100)
    tasks = tuple({2 * i: 2000, 2 * i + 1: 200} for i in range(5))
    return LifelongCase("unequal", 20, tasks, lambda c, s: kinematic_points(fams, c, s, noise=0.3),
                        seed, "random kinematic families, sizes 10:1 in every task, noise 0.3 m")


def _case_varied(seed: int) -> LifelongCase:
    fams = kinematic_families(10, seed + 200)
    noise = torch.logspace(math.log10(0.05), 0.0, 10, dtype=torch.float64)
    noise = noise[torch.randperm(10, generator=torch.Generator().manual_seed(40_000 + seed))]
    tasks = ({0: 1000, 1: 1000, 2: 1000, 3: 1000}, {4: 1000, 5: 1000},
             {6: 1000, 7: 1000, 8: 1000}, {9: 1000, 2: 500})
    return LifelongCase("varied", 20, tasks,
                        lambda c, s: kinematic_points(fams, c, s, noise=noise.tolist()), seed,
                        "random kinematic families, 4/2/3/2 per task (the last revisits one), "
                        "per-family noise 0.05-1 m")


def _case_traj64(seed: int) -> LifelongCase:
    fams = kinematic_families(10, seed + 300, waypoints=32, dt=0.2)
    tasks = ({0: 1000, 1: 1000, 2: 1000}, {3: 1000, 4: 1000, 5: 1000}, {6: 1000, 7: 1000},
             {8: 1000, 9: 1000})
    return LifelongCase("traj64", 64, tasks,
                        lambda c, s: kinematic_points(fams, c, s, noise=0.3, waypoints=32, dt=0.2),
                        seed, "64-d: random kinematic families, 32 waypoints 0.2 s apart, noise 0.3 m")


def _case_features64(seed: int) -> LifelongCase:
    fams = manifold_families(10, 64, seed)
    return LifelongCase("features64", 64, _pairs(range(10), 1000),
                        lambda c, s: manifold_points(fams, c, s, noise=0.1), seed,
                        "64-d: random curved 2-d manifolds (feature-like), noise 0.1")


def _case_gauss64(seed: int) -> LifelongCase:
    fams = gaussian_families(10, 64, seed)
    tasks = ({0: 1200, 1: 600, 2: 300}, {3: 1200, 4: 600, 5: 300}, {6: 1200, 7: 300, 1: 300},
             {8: 1200, 9: 300})
    return LifelongCase("gauss64", 64, tasks, lambda c, s: gaussian_points(fams, c, s), seed,
                        "64-d: random correlated Gaussians, sizes 4:1, 2-3 per task, one revisit")


def _case_benchmark(seed: int) -> LifelongCase:
    tasks = tuple({FAMILIES.index(a): 2000, FAMILIES.index(b): 2000} for a, b in TASK_FAMILIES)

    def sample(counts: dict, s: int) -> tuple[Tensor, Tensor]:
        xs, ys = [], []
        for j, (f, c) in enumerate(counts.items()):
            x, y = trajectory_families(c, (FAMILIES[f],), seed=100 * s + j)
            xs.append(x)
            ys.append(y)
        return _shuffle(torch.cat(xs), torch.cat(ys), torch.Generator().manual_seed(s))

    return LifelongCase("benchmark", 20, tasks, sample, seed,
                        "the project's own families (trajectory_families, TASK_FAMILIES), noise 0.5 m")


#: name -> ``f(seed) -> LifelongCase``: the lifelong suite (see :func:`lifelong_case`).
LIFELONG_CASES: dict[str, Callable[[int], LifelongCase]] = {
    "issue18": _case_issue18,
    "benchmark": _case_benchmark,
    "unequal": _case_unequal,
    "features64": _case_features64,
    "precise": _case_precise,
    "noisy": _case_noisy,
    "revisit": _case_revisit,
    "varied": _case_varied,
    "traj64": _case_traj64,
    "gauss64": _case_gauss64,
}


def lifelong_case(name: str, seed: int = 0) -> LifelongCase:
    """The lifelong case ``name`` (:data:`LIFELONG_CASES`) drawn with ``seed``.

    >>> case = lifelong_case("issue18")
    >>> case.n_families, len(case.tasks), case.dim
    (10, 5, 20)
    """
    try:
        return LIFELONG_CASES[name](int(seed))
    except KeyError:
        raise ValueError(f"unknown lifelong case {name!r}; known: {', '.join(LIFELONG_CASES)}") from None


def run_lifelong(case: LifelongCase, model, n_laps: int = 50) -> dict:
    """Fit ``model`` task by task (``fit`` then ``end_task``), score it on fresh points.

    Returns ``kept`` (families with >= 80 % of their fresh points in components they own),
    ``ari`` (adjusted Rand index on the fresh points of every family seen), ``k`` (the
    model's components) and per task ``k_per_task``; no data passes between tasks.

    >>> from dell_rl.dpmm import DPMM
    >>> r = run_lifelong(lifelong_case("issue18"), DPMM(dim=20))
    >>> r["families"], r["kept"] >= 9
    (10, True)
    """
    from sklearn.metrics import adjusted_rand_score

    ks = []
    for i in range(len(case.tasks)):
        x, _ = case.task(i)
        model.fit(x, n_laps=n_laps)
        model.end_task()
        ks.append(model.n_components)
    x, y = case.fresh()
    pred = model.predict(x).cpu()
    surv = family_survival(y, pred)
    return {
        "case": case.name, "seed": case.seed, "families": case.n_families,
        "kept": sum(v >= 0.8 for v in surv.values()),
        "ari": float(adjusted_rand_score(y.numpy(), pred.numpy())),
        "k": model.n_components, "k_per_task": ks, "survival": surv,
    }
