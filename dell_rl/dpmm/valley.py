"""The density-valley test of birth proposals: children must be separated by a gap.

Diagonal Gaussians fit a curved or elongated family poorly, so the ELBO alone keeps cutting
one family into thin pieces (issue 18: 10 families, 64 components). A birth's children are
therefore grouped before the ELBO judges them: two children stay apart only when the data
they share, projected on the (diagonal Fisher) direction between their means, has a density
valley between the two means at most ``rho`` times the lower of the two peaks around it
(a one-dimensional kernel density, each child smoothed with its own Silverman bandwidth).
Children joined by a chain of "no valley" pairs become one child. This is the split test of
dip-means (Kalogeratos & Likas 2012) with a valley ratio instead of the dip statistic; it
only ever removes proposals, so every accepted move still raises the ELBO.

The parent's frozen past (statistics without data) enters child 0 as a Gaussian bump with
the frozen mean and (diagonal) variance, so a new family that an old component absorbed
still shows its gap from that component.
"""

from __future__ import annotations

import torch
from torch import Tensor

from dell_rl.dpmm.stats import Stats

__all__ = ["child_groups", "valley_ratio"]

_GRID = 256
_MAX_ROWS = 4000
_SQRT2PI = 2.5066282746310002


def _kde(p: Tensor, w: Tensor, grid: Tensor, h: float) -> Tensor:
    """Weighted Gaussian kernel density (unnormalised: integrates to ``w.sum()``) on ``grid``."""
    if p.numel() == 0:
        return torch.zeros_like(grid)
    u = (grid[:, None] - p[None, :]) / h
    return (torch.exp(-0.5 * u * u) @ w) / (h * _SQRT2PI)


def _silverman(p: Tensor, w: Tensor) -> float:
    n = float(w.sum())
    mu = float((w * p).sum()) / n
    sd = float(((w * (p - mu) ** 2).sum() / n).sqrt())
    return 1.06 * max(sd, 1e-12) * max(n, 2.0) ** -0.2


def valley_ratio(
    p: Tensor, wi: Tensor, wj: Tensor, mi: float, mj: float,
    extra: tuple[float, float, float] | None = None,
) -> float:
    """Valley-to-peak ratio of the density ``wi``-KDE + ``wj``-KDE of projections ``p``.

    ``mi < mj`` are the children's projected means; ``extra = (mass, mean, var)`` adds a
    Gaussian bump to child ``i`` (its frozen past). Returns ``min density on [mi, mj]``
    divided by the lower of the highest densities left and right of that minimum: about 1
    for a unimodal density, small for two separated modes.

    >>> import torch
    >>> p = torch.cat([torch.randn(500), torch.randn(500) + 8]).double()
    >>> wi, wj = (p < 4).double(), (p >= 4).double()
    >>> valley_ratio(p, wi, wj, 0.0, 8.0) < 0.05
    True
    >>> q = torch.linspace(-3, 3, 1000, dtype=torch.float64)   # one flat family cut in two
    >>> valley_ratio(q, (q < 0).double(), (q >= 0).double(), -1.5, 1.5) > 0.9
    True
    """
    ni, nj = float(wi.sum()), float(wj.sum())
    hi = _silverman(p, wi) if ni > 0 else None
    hj = _silverman(p, wj) if nj > 0 else None
    lo, up = min(float(p.min()), mi), max(float(p.max()), mj)
    if extra is not None:
        sd = max(extra[2], 0.0) ** 0.5
        lo, up = min(lo, extra[1] - 3 * sd), max(up, extra[1] + 3 * sd)
    if not up > lo:
        return 1.0
    grid = torch.linspace(lo, up, _GRID, dtype=p.dtype, device=p.device)
    dens = torch.zeros_like(grid)
    if hi is not None:
        dens += _kde(p, wi, grid, hi)
    if hj is not None:
        dens += _kde(p, wj, grid, hj)
    if extra is not None and extra[0] > 0:
        h0 = hi if hi is not None else max(extra[2], 1e-24) ** 0.5 * max(extra[0], 2.0) ** -0.2
        var = max(extra[2], 0.0) + h0 * h0
        dens += extra[0] * torch.exp(-0.5 * (grid - extra[1]) ** 2 / var) / (var**0.5 * _SQRT2PI)
    between = ((grid >= mi) & (grid <= mj)).nonzero().squeeze(1)
    if between.numel() == 0:
        return 1.0
    v = int(between[dens[between].argmin()])
    left, right = float(dens[: v + 1].max()), float(dens[v:].max())
    peak = min(left, right)
    return float(dens[v]) / peak if peak > 0 else 1.0


def child_groups(
    x: Tensor, w: Tensor, s: Tensor, rho: float, fixed0: Stats | None = None,
    floor: float = 1e-6, min_mass: float = 8.0, generator: torch.Generator | None = None,
) -> Tensor:
    """Group the children ``s [n, J]`` of a split of rows ``x`` (weights ``w``).

    Returns ``group [J]`` (int64, child 0 in group 0, groups numbered by their first child):
    children ``i`` and ``j`` share a group when joined by a chain of pairs whose
    :func:`valley_ratio` is above ``rho``. A child lighter than ``min_mass`` joins its
    nearest sibling. ``floor`` bounds the variances of the projection direction below.

    >>> import torch
    >>> g = torch.Generator().manual_seed(0)
    >>> x = torch.cat([torch.randn(300, 2, generator=g), torch.randn(300, 2, generator=g) + 9])
    >>> s = torch.zeros(600, 3, dtype=torch.float64)  # a split that cuts the first blob in two
    >>> s[:150, 0], s[150:300, 1], s[300:, 2] = 1.0, 1.0, 1.0
    >>> child_groups(x.double(), torch.ones(600, dtype=torch.float64), s, rho=0.8).tolist()
    [0, 0, 1]
    """
    n, j = s.shape
    gen = generator if generator is not None else torch.Generator().manual_seed(0)
    perm = torch.randperm(n, generator=gen).to(x.device)
    if n > 2 * _MAX_ROWS:  # the test needs the shape, not every row
        perm = perm[: 2 * _MAX_ROWS]
    # directions and means from one half of the rows, densities from the other: a direction
    # fitted to the same rows would show a valley even inside one Gaussian (d ~ n)
    half = perm.numel() // 2
    fit_rows, test_rows = perm[:half], perm[half:]
    if half < 2:
        fit_rows = test_rows = perm
    total = max(float(w.sum()), 1e-300)
    mass = (s * w[:, None]).sum(0)
    if fixed0 is not None:
        mass = mass.clone()
        mass[0] += fixed0.N
    # the past enters each half in the proportion of that half's rows
    mean, var = _moments(x[fit_rows], w[fit_rows], s[fit_rows], fixed0,
                         float(w[fit_rows].sum()) / total)
    xt, wst = x[test_rows], s[test_rows] * w[test_rows, None]
    fshare = float(w[test_rows].sum()) / total
    fvar = fmean = None
    if fixed0 is not None and float(fixed0.N) > 0:
        fmean = fixed0.Sx / fixed0.N
        fvar = (fixed0.Sxx / fixed0.N - fmean**2).clamp_min(0.0)
    parent = list(range(j))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    def union(a: int, b: int) -> None:
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)

    heavy = [c for c in range(j) if float(mass[c]) >= min_mass]
    for c in range(j):
        if float(mass[c]) < min_mass:
            others = [o for o in (heavy or range(j)) if o != c]
            if others:
                d2 = ((mean[others] - mean[c]) ** 2).sum(1)
                union(c, others[int(d2.argmin())])
    scale = float(var.mean()) if var.numel() else 1.0
    for a_i, a in enumerate(heavy):
        for b in heavy[a_i + 1:]:
            if find(a) == find(b):
                continue
            d = (mean[b] - mean[a]) / (var[a] + var[b] + floor * max(scale, 1e-300))
            norm = float(d.norm())
            if not norm > 0:
                union(a, b)
                continue
            d = d / norm
            p = xt @ d
            ma, mb = float(mean[a] @ d), float(mean[b] @ d)
            extra = None
            if fvar is not None and a == 0:
                extra = (fshare * float(fixed0.N), float(fmean @ d), float((d * d * fvar).sum()))
            wa, wb = wst[:, a], wst[:, b]
            if ma > mb:  # valley_ratio wants the left child first; the bump stays with child 0
                ratio = _ratio_flipped(p, wa, wb, ma, mb, extra)
            else:
                ratio = valley_ratio(p, wa, wb, ma, mb, extra)
            if ratio > rho:
                union(a, b)
    roots = [find(c) for c in range(j)]
    order: dict[int, int] = {}
    for r in roots:
        order.setdefault(r, len(order))
    return torch.tensor([order[r] for r in roots], dtype=torch.int64)


def _moments(x: Tensor, w: Tensor, s: Tensor, fixed0: Stats | None, share: float):
    """Children's means and diagonal variances (child 0 with ``share`` of its frozen past)."""
    ws = s * w[:, None]
    mass, sx, sxx = ws.sum(0), ws.T @ x, ws.T @ (x * x)
    if fixed0 is not None:
        mass, sx, sxx = mass.clone(), sx.clone(), sxx.clone()
        mass[0] += share * fixed0.N
        sx[0] += share * fixed0.Sx
        sxx[0] += share * fixed0.Sxx
    mean = sx / mass.clamp_min(1e-300)[:, None]
    var = (sxx / mass.clamp_min(1e-300)[:, None] - mean**2).clamp_min(0.0)
    return mean, var


def _ratio_flipped(p, wa, wb, ma, mb, extra):
    """:func:`valley_ratio` with the axis flipped so that the left child comes first."""
    ex = None if extra is None else (extra[0], -extra[1], extra[2])
    return valley_ratio(-p, wa, wb, -ma, -mb, ex)
