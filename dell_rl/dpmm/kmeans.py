"""Weighted k-means++ seeding and Lloyd iterations, batched in torch (used to seed births)."""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["kmeans", "kmeans_pp", "sq_distances"]


def sq_distances(x: Tensor, centers: Tensor) -> Tensor:
    """Squared Euclidean distances ``[n, k]`` by one matmul, clamped at zero."""
    d = (x * x).sum(1, keepdim=True) - 2.0 * x @ centers.T + (centers * centers).sum(1)
    return d.clamp_min_(0.0)


def kmeans_pp(
    x: Tensor, k: int, generator: torch.Generator, weights: Tensor | None = None,
    first: Tensor | None = None,
) -> Tensor:
    """``k`` seeds chosen by (weighted) k-means++; ``first`` fixes the first seed if given.

    Duplicate points never give duplicate seeds unless all points coincide; fewer than ``k``
    seeds are returned when ``x`` has fewer distinct rows.

    >>> import torch
    >>> g = torch.Generator().manual_seed(0)
    >>> x = torch.tensor([[0.0], [0.1], [10.0], [10.1]], dtype=torch.float64)
    >>> sorted(round(v) for v in kmeans_pp(x, 2, g).flatten().tolist())
    [0, 10]
    """
    n = x.shape[0]
    w = torch.ones(n, dtype=x.dtype, device=x.device) if weights is None else weights.clamp_min(0)
    if first is None:
        p = (w / w.sum()).cpu() if float(w.sum()) > 0 else None
        i0 = int(torch.multinomial(p, 1, generator=generator)) if p is not None else 0
        centers = [x[i0]]
    else:
        centers = [first.to(x)]
    d2 = sq_distances(x, centers[0][None]).squeeze(1)
    for _ in range(1, k):
        score = (w * d2).cpu()
        total = float(score.sum())
        if not total > 0.0:
            break
        i = int(torch.multinomial(score / total, 1, generator=generator))
        centers.append(x[i])
        d2 = torch.minimum(d2, sq_distances(x, x[i][None]).squeeze(1))
    return torch.stack(centers)


def kmeans(
    x: Tensor, k: int, generator: torch.Generator, n_iter: int = 10, weights: Tensor | None = None,
    first: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Weighted Lloyd k-means from k-means++ seeds; returns ``(centers [k', D], labels [n])``.

    Empty clusters keep their previous centre. ``first`` pins the first seed (it still moves).

    >>> import torch
    >>> g = torch.Generator().manual_seed(0)
    >>> x = torch.cat([torch.zeros(5, 2), torch.ones(5, 2) * 4]).double()
    >>> c, lab = kmeans(x, 2, g)
    >>> int(lab[:5].unique().numel()), int(lab[5:].unique().numel())
    (1, 1)
    """
    w = torch.ones(x.shape[0], dtype=x.dtype, device=x.device) if weights is None else weights
    centers = kmeans_pp(x, k, generator, weights=w, first=first)
    labels = sq_distances(x, centers).argmin(1)
    for _ in range(n_iter):
        onehot = torch.zeros(x.shape[0], centers.shape[0], dtype=x.dtype, device=x.device)
        onehot.scatter_(1, labels[:, None], 1.0)
        onehot *= w[:, None]
        mass = onehot.sum(0)
        new = (onehot.T @ x) / mass.clamp_min(1e-300)[:, None]
        centers = torch.where((mass > 0)[:, None], new, centers)
        new_labels = sq_distances(x, centers).argmin(1)
        if bool((new_labels == labels).all()):
            break
        labels = new_labels
    return centers, labels
