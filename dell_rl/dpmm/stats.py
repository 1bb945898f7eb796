"""Memoized sufficient statistics of one memo (a data batch, a task, or the frozen past).

A memo holds, per component ``k``: the soft count ``N_k``, ``Sx_k = sum_n r_nk x_n``,
``Sxx_k = sum_n r_nk x_n**2`` (elementwise), the assignment entropy ``H_k = -sum_n r_nk log r_nk``
and, for memos whose data is gone, ``C_jk``: an upper bound on how much entropy is lost when
``j`` and ``k`` merge (``H_j + H_k - H_{j+k}``), so merges stay judged by a lower bound on the
merged entropy without the data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["Stats", "entropy_correction"]

LOG2 = math.log(2.0)


def _xlogx(x: Tensor) -> Tensor:
    return torch.special.xlogy(x, x)


def entropy_correction(r: Tensor, top: int = 8) -> Tensor:
    """Pairwise merge entropy loss ``C_jk = sum_n [f(r_nj + r_nk) - f(r_nj) - f(r_nk)]``.

    ``f(x) = x log x``. Computed over each row's ``top`` largest responsibilities: exact when
    a row has at most ``top`` non-zero entries (the usual case; the rest underflow), else it
    leaves out pairs whose smaller member is below the row's ``top``-th largest value.
    Returns a symmetric ``[K, K]`` float64 matrix with a zero diagonal.

    >>> import torch
    >>> r = torch.tensor([[0.5, 0.5, 0.0]], dtype=torch.float64)
    >>> round(float(entropy_correction(r)[0, 1]), 6)  # merging loses log 2
    0.693147
    """
    n, k = r.shape
    out = torch.zeros(k * k, dtype=r.dtype, device=r.device)
    if n == 0 or k < 2:
        return out.view(k, k)
    t = min(top, k)
    vals, idx = r.topk(t, dim=1)
    fv = _xlogx(vals)
    for a in range(t):
        for b in range(a + 1, t):
            c = _xlogx(vals[:, a] + vals[:, b]) - fv[:, a] - fv[:, b]
            out.index_add_(0, idx[:, a] * k + idx[:, b], c)
    out = out.view(k, k)
    out = out + out.T
    out.fill_diagonal_(0.0)
    return out.clamp_min_(0.0)


@dataclass
class Stats:
    """Sufficient statistics of one memo, float64. ``C`` is ``None`` for memos with data.

    >>> import torch
    >>> x = torch.randn(5, 3, dtype=torch.float64)
    >>> r = torch.full((5, 2), 0.5, dtype=torch.float64)
    >>> s = Stats.from_resp(x, x * x, r)
    >>> s.N.tolist()
    [2.5, 2.5]
    """

    N: Tensor
    Sx: Tensor
    Sxx: Tensor
    H: Tensor
    C: Tensor | None = None

    @classmethod
    def zeros(cls, k: int, d: int, device, with_c: bool = False) -> Stats:
        z = dict(dtype=torch.float64, device=device)
        return cls(
            torch.zeros(k, **z), torch.zeros(k, d, **z), torch.zeros(k, d, **z), torch.zeros(k, **z),
            torch.zeros(k, k, **z) if with_c else None,
        )

    @classmethod
    def from_resp(cls, x: Tensor, x2: Tensor, r: Tensor, with_c: bool = False) -> Stats:
        """Statistics of rows ``x`` (with ``x2 = x**2``) under responsibilities ``r [n, K]``."""
        return cls(
            r.sum(0), r.T @ x, r.T @ x2, -_xlogx(r).sum(0),
            entropy_correction(r) if with_c else None,
        )

    @property
    def K(self) -> int:
        return self.N.shape[0]

    def __add__(self, other: Stats) -> Stats:
        c = None
        if self.C is not None and other.C is not None:
            c = self.C + other.C
        elif self.C is not None or other.C is not None:
            c = self.C if self.C is not None else other.C
        return Stats(self.N + other.N, self.Sx + other.Sx, self.Sxx + other.Sxx, self.H + other.H, c)

    def clone(self) -> Stats:
        return Stats(self.N.clone(), self.Sx.clone(), self.Sxx.clone(), self.H.clone(),
                     None if self.C is None else self.C.clone())

    def select(self, idx: Tensor) -> Stats:
        """Rows ``idx`` in that order (a permutation, or a subset for deletes)."""
        c = None if self.C is None else self.C[idx][:, idx]
        return Stats(self.N[idx], self.Sx[idx], self.Sxx[idx], self.H[idx], c)

    def append(self, n: int) -> Stats:
        """``n`` empty components appended at the end."""
        z = Stats.zeros(n, self.Sx.shape[1], self.N.device, with_c=False)
        c = None
        if self.C is not None:
            k = self.K
            c = torch.zeros(k + n, k + n, dtype=torch.float64, device=self.N.device)
            c[:k, :k] = self.C
        return Stats(torch.cat([self.N, z.N]), torch.cat([self.Sx, z.Sx]),
                     torch.cat([self.Sxx, z.Sxx]), torch.cat([self.H, z.H]), c)

    def merged(self, j: int, k: int) -> Stats:
        """Components ``j`` and ``k`` merged into ``j`` (``k`` removed).

        The merged entropy uses ``C`` (a lower bound ``H_j + H_k - C_jk``, never below zero),
        and the merged row of ``C`` is the sum of both rows (valid: the pairwise loss is
        subadditive), capped at ``log 2`` per unit of mass.
        """
        n, sx, sxx, h = self.N.clone(), self.Sx.clone(), self.Sxx.clone(), self.H.clone()
        c = None if self.C is None else self.C.clone()
        n[j] += n[k]
        sx[j] += sx[k]
        sxx[j] += sxx[k]
        if c is not None:
            h[j] = (h[j] + h[k] - c[j, k]).clamp_min(0.0)
            row = torch.minimum(c[j] + c[k], LOG2 * (n[j] + n))
            c[j], c[:, j] = row, row
            c[j, j] = 0.0
        else:
            h[j] = h[j] + h[k]
        keep = torch.tensor([i for i in range(self.K) if i != k], device=self.N.device)
        return Stats(n, sx, sxx, h, c).select(keep)

    def has_nan(self) -> bool:
        ts = [self.N, self.Sx, self.Sxx, self.H] + ([self.C] if self.C is not None else [])
        return any(not bool(torch.isfinite(t).all()) for t in ts)

    def state(self) -> dict[str, Tensor]:
        d = {"N": self.N, "Sx": self.Sx, "Sxx": self.Sxx, "H": self.H}
        if self.C is not None:
            d["C"] = self.C
        return {k: v.detach().cpu().clone() for k, v in d.items()}

    @classmethod
    def from_state(cls, d: dict[str, Tensor], device) -> Stats:
        g = {k: v.to(device=device, dtype=torch.float64) for k, v in d.items()}
        return cls(g["N"], g["Sx"], g["Sxx"], g["H"], g.get("C"))
