"""Memoized sufficient statistics of one memo (a data batch, a task, or the frozen past).

A memo holds, per component ``k``: the soft count ``N_k``, ``Sx_k = sum_n r_nk x_n``,
``Sxx_k = sum_n r_nk x_n**2`` (elementwise), the assignment entropy ``H_k = -sum_n r_nk log r_nk``
and, for memos whose data is gone, ``C_jk``: an upper bound on how much entropy is lost when
``j`` and ``k`` merge (``H_j + H_k - H_{j+k}``), so merges stay judged by a lower bound on the
merged entropy without the data. Memos that outlive their data may also keep
``F_k = sum_n r_nk x_n x_n^T`` (full second moments): with them the memo can be carried
exactly through any later affine change of the feature space (:meth:`Stats.affine`), so the
standardisation and rotation can follow the data of later tasks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["Stats", "entropy_correction", "full_moments", "summed"]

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


def full_moments(x: Tensor, r: Tensor) -> Tensor:
    """``F_k = sum_n r_nk x_n x_n^T``, ``[K, D, D]``; only rows with ``r_nk > 0`` are touched."""
    k, d = r.shape[1], x.shape[1]
    out = torch.zeros(k, d, d, dtype=x.dtype, device=x.device)
    for j in range(k):
        rows = (r[:, j] > 0).nonzero().squeeze(1)
        if rows.numel():
            xr = x[rows]
            out[j] = (xr * r[rows, j, None]).T @ xr
    return 0.5 * (out + out.transpose(1, 2))


@dataclass
class Stats:
    """Sufficient statistics of one memo, float64. ``C`` is ``None`` for memos with data.

    ``F`` (``[K, D, D]``, optional) holds full second moments; its diagonal equals ``Sxx``.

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
    F: Tensor | None = None

    @classmethod
    def zeros(cls, k: int, d: int, device, with_c: bool = False, with_f: bool = False) -> Stats:
        z = dict(dtype=torch.float64, device=device)
        return cls(
            torch.zeros(k, **z), torch.zeros(k, d, **z), torch.zeros(k, d, **z), torch.zeros(k, **z),
            torch.zeros(k, k, **z) if with_c else None,
            torch.zeros(k, d, d, **z) if with_f else None,
        )

    @classmethod
    def from_resp(cls, x: Tensor, x2: Tensor, r: Tensor, with_c: bool = False,
                  with_f: bool = False) -> Stats:
        """Statistics of rows ``x`` (with ``x2 = x**2``) under responsibilities ``r [n, K]``."""
        return cls(
            r.sum(0), r.T @ x, r.T @ x2, -_xlogx(r).sum(0),
            entropy_correction(r) if with_c else None,
            full_moments(x, r) if with_f else None,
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
        # full moments survive only if both sides have them (else they would be wrong)
        f = self.F + other.F if self.F is not None and other.F is not None else None
        return Stats(self.N + other.N, self.Sx + other.Sx, self.Sxx + other.Sxx, self.H + other.H,
                     c, f)

    def clone(self) -> Stats:
        return Stats(self.N.clone(), self.Sx.clone(), self.Sxx.clone(), self.H.clone(),
                     None if self.C is None else self.C.clone(),
                     None if self.F is None else self.F.clone())

    def select(self, idx: Tensor) -> Stats:
        """Rows ``idx`` in that order (a permutation, or a subset for deletes)."""
        c = None if self.C is None else self.C[idx][:, idx]
        f = None if self.F is None else self.F[idx]
        return Stats(self.N[idx], self.Sx[idx], self.Sxx[idx], self.H[idx], c, f)

    def append(self, n: int) -> Stats:
        """``n`` empty components appended at the end."""
        z = Stats.zeros(n, self.Sx.shape[1], self.N.device, with_c=False, with_f=self.F is not None)
        c = None
        if self.C is not None:
            k = self.K
            c = torch.zeros(k + n, k + n, dtype=torch.float64, device=self.N.device)
            c[:k, :k] = self.C
        f = None if self.F is None else torch.cat([self.F, z.F])
        return Stats(torch.cat([self.N, z.N]), torch.cat([self.Sx, z.Sx]),
                     torch.cat([self.Sxx, z.Sxx]), torch.cat([self.H, z.H]), c, f)

    def affine(self, a: Tensor, b: Tensor) -> Stats:
        """The statistics of the same ``q(z)`` after the feature change ``x -> x @ a + b``.

        Exact; needs the full moments ``F``. ``H`` and ``C`` depend on ``q(z)`` only.

        >>> import torch
        >>> x = torch.randn(6, 2, dtype=torch.float64)
        >>> r = torch.rand(6, 3, dtype=torch.float64)
        >>> a, b = torch.randn(2, 2, dtype=torch.float64), torch.randn(2, dtype=torch.float64)
        >>> y = x @ a + b
        >>> s, t = Stats.from_resp(x, x * x, r, with_f=True).affine(a, b), Stats.from_resp(y, y * y, r)
        >>> bool(torch.allclose(s.Sx, t.Sx) and torch.allclose(s.Sxx, t.Sxx))
        True
        """
        if self.F is None:
            raise ValueError("an affine change of features needs the full second moments F")
        sx = self.Sx @ a
        cross = (self.Sx @ a)[:, :, None] * b[None, None, :]
        f = a.T @ self.F @ a + cross + cross.transpose(1, 2) + self.N[:, None, None] * torch.outer(b, b)
        f = 0.5 * (f + f.transpose(1, 2))
        sx = sx + self.N[:, None] * b
        sxx = torch.diagonal(f, dim1=1, dim2=2).clamp_min(0.0).clone()
        return Stats(self.N.clone(), sx, sxx, self.H.clone(),
                     None if self.C is None else self.C.clone(), f)

    def merged(self, j: int, k: int) -> Stats:
        """Components ``j`` and ``k`` merged into ``j`` (``k`` removed).

        The merged entropy uses ``C`` (a lower bound ``H_j + H_k - C_jk``, never below zero),
        and the merged row of ``C`` is the sum of both rows (valid: the pairwise loss is
        subadditive), capped at ``log 2`` per unit of mass.
        """
        n, sx, sxx, h = self.N.clone(), self.Sx.clone(), self.Sxx.clone(), self.H.clone()
        c = None if self.C is None else self.C.clone()
        f = None if self.F is None else self.F.clone()
        n[j] += n[k]
        sx[j] += sx[k]
        sxx[j] += sxx[k]
        if f is not None:
            f[j] += f[k]
        if c is not None:
            h[j] = (h[j] + h[k] - c[j, k]).clamp_min(0.0)
            row = torch.minimum(c[j] + c[k], LOG2 * (n[j] + n))
            c[j], c[:, j] = row, row
            c[j, j] = 0.0
        else:
            h[j] = h[j] + h[k]
        keep = torch.tensor([i for i in range(self.K) if i != k], device=self.N.device)
        return Stats(n, sx, sxx, h, c, f).select(keep)

    def has_nan(self) -> bool:
        ts = [self.N, self.Sx, self.Sxx, self.H] + [t for t in (self.C, self.F) if t is not None]
        return any(not bool(torch.isfinite(t).all()) for t in ts)

    def state(self) -> dict[str, Tensor]:
        d = {"N": self.N, "Sx": self.Sx, "Sxx": self.Sxx, "H": self.H}
        if self.C is not None:
            d["C"] = self.C
        if self.F is not None:
            d["F"] = self.F
        return {k: v.detach().cpu().clone() for k, v in d.items()}

    @classmethod
    def from_state(cls, d: dict[str, Tensor], device) -> Stats:
        g = {k: v.to(device=device, dtype=torch.float64) for k, v in d.items()}
        return cls(g["N"], g["Sx"], g["Sxx"], g["H"], g.get("C"), g.get("F"))


def summed(memos: list[Stats]) -> Stats:
    """``N``, ``Sx``, ``Sxx`` and ``H`` of ``memos`` added up, in their order (``C``, ``F`` left out).

    >>> import torch
    >>> s = Stats.zeros(2, 3, "cpu", with_c=True)
    >>> s.N += 1.0
    >>> t = summed([s, s])
    >>> t.N.tolist(), t.C is None
    ([2.0, 2.0], True)
    """
    out = Stats(memos[0].N.clone(), memos[0].Sx.clone(), memos[0].Sxx.clone(), memos[0].H.clone())
    for m in memos[1:]:
        out.N += m.N
        out.Sx += m.Sx
        out.Sxx += m.Sxx
        out.H += m.H
    return out
