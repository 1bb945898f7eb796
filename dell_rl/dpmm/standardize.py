"""Feature scaling and an optional PCA projection, fitted on the first data, kept in the state.

Re-standardising on a later task moves every frozen summary of the past, so the map changes
only through :meth:`FeatureMap.refit`, which returns the exact affine change of model space
that the memos must follow (:meth:`dell_rl.dpmm.stats.Stats.affine`, which needs their full
second moments). Without full moments the map stays as the first data fixed it.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["FeatureMap", "principal_axes"]


def principal_axes(evals: Tensor, evecs: Tensor, n: float, ties: float = 1.0) -> Tensor:
    """The principal axes ``evecs [D, K]`` (columns, ``evals`` largest first) with ties settled.

    Eigenvalues of ``n`` rows closer than ``ties`` sampling standard errors (``sqrt(2 / n)``,
    relative) are tied: the data cannot tell their axes apart. Within a run of tied eigenvalues
    (all within that of the run's largest) any rotation of the axes diagonalises the covariance
    about as well, and the one an eigensolver returns mixes coordinates at random: three blobs
    in a row along x, standardised, have unit variance on x and y, and a 45 degree turn makes
    them diagonal stripes that no diagonal component fits. Inside such a run the axes are
    turned to lie as close to the coordinate axes as the run's span allows (they diagonalise
    ``diag(D, ..., 1)`` there, the earliest coordinates first); each axis' largest entry is
    made positive.

    >>> import torch
    >>> turn = torch.tensor([[1.0, 1.0], [-1.0, 1.0]], dtype=torch.float64) / 2**0.5
    >>> principal_axes(torch.tensor([1.02, 1.0], dtype=torch.float64), turn, n=900).round(decimals=3).tolist()
    [[1.0, 0.0], [0.0, 1.0]]
    >>> principal_axes(torch.tensor([2.0, 1.0], dtype=torch.float64), turn, n=900).round(decimals=3).tolist()
    [[0.707, 0.707], [-0.707, 0.707]]
    """
    axes = evecs.clone()
    k = evals.shape[0]
    tol = float(ties) * math.sqrt(2.0 / max(float(n), 2.0))
    weight = torch.arange(axes.shape[0], 0, -1, dtype=axes.dtype, device=axes.device)
    start = 0
    for i in range(1, k + 1):
        if i < k and float(evals[start] - evals[i]) <= tol * float(evals[start].abs().clamp_min(1e-300)):
            continue
        if i - start > 1:
            v = axes[:, start:i]
            _, turn = torch.linalg.eigh(v.T @ (weight[:, None] * v))
            axes[:, start:i] = v @ turn.flip(1)
        start = i
    big = axes.abs().argmax(0)
    sign = torch.sign(axes[big, torch.arange(k, device=axes.device)])
    return (axes * torch.where(sign == 0, torch.ones_like(sign), sign)).contiguous()


class FeatureMap:
    """``z = ((x - shift) / scale) @ projection`` (projection optional), float64.

    >>> import torch
    >>> x = torch.tensor([[1.0, 1e6], [3.0, 3e6]])
    >>> fm = FeatureMap.fit(x.double(), projection_dim=None, generator=torch.Generator())
    >>> fm.transform(x.double()).tolist()
    [[-1.0, -1.0], [1.0, 1.0]]
    """

    def __init__(self, shift: Tensor, scale: Tensor, projection: Tensor | None = None):
        self.shift = shift
        self.scale = scale
        self.projection = projection

    @classmethod
    def fit(
        cls, x: Tensor, projection_dim: int | None, generator: torch.Generator,
        standardize: bool = True, max_pca_points: int = 5000, ties: float = 1.0,
    ) -> FeatureMap:
        d = x.shape[1]
        if standardize:
            shift = x.mean(0)
            std = x.std(0, unbiased=False) if x.shape[0] > 1 else torch.zeros_like(shift)
            ok = torch.isfinite(std) & (std > 1e-12 * shift.abs().clamp_min(1e-300))
            scale = torch.where(ok, std, torch.ones_like(std))
        else:
            shift, scale = torch.zeros(d, dtype=x.dtype, device=x.device), torch.ones(
                d, dtype=x.dtype, device=x.device)
        proj = None
        if projection_dim is not None:
            projection_dim = min(int(projection_dim), d)
            z = (x - shift) / scale
            if z.shape[0] > max_pca_points:
                z = z[torch.randperm(z.shape[0], generator=generator)[:max_pca_points].to(z.device)]
            z = z - z.mean(0)
            _, sv, vh = torch.linalg.svd(z, full_matrices=False)
            proj = principal_axes(sv**2 / z.shape[0], vh.T, z.shape[0], ties)[:, :projection_dim]
            if proj.shape[1] < projection_dim:  # fewer rows than requested: random complement
                extra = torch.randn(d, projection_dim - proj.shape[1], generator=generator,
                                    dtype=x.dtype).to(x.device)
                extra -= proj @ (proj.T @ extra)
                q, _ = torch.linalg.qr(extra)
                proj = torch.cat([proj, q], 1)
        return cls(shift, scale, proj)

    def refit(self, n: float, s1: Tensor, s2: Tensor, standardize: bool = True, ties: float = 1.0,
              ) -> tuple[FeatureMap, Tensor, Tensor]:
        """Refit on data known only by its model-space moments; returns ``(map, a, b)``.

        ``n`` rows with ``s1 = sum z`` and ``s2 = sum z z^T`` (``z`` in this map's space). The
        new map standardises those data (when ``standardize``) and, if this map has a full
        rotation, rotates onto their principal axes (exact covariance, largest first). Any
        point then maps as ``z_new = z @ a + b``. Needs no projection or a square one.

        >>> import torch
        >>> x = torch.randn(50, 3, dtype=torch.float64) * torch.tensor([1.0, 5.0, 0.2]) + 3
        >>> fm = FeatureMap.fit(x[:10], 3, torch.Generator().manual_seed(0))
        >>> z = fm.transform(x)
        >>> new, a, b = fm.refit(50.0, z.sum(0), z.T @ z)
        >>> bool(torch.allclose(z @ a + b, new.transform(x)))
        True
        """
        d = self.shift.shape[0]
        if self.projection is not None and self.projection.shape != (d, d):
            raise ValueError("refit needs no projection or a full (square) rotation")
        eye = torch.eye(d, dtype=self.shift.dtype, device=self.shift.device)
        p = eye if self.projection is None else self.projection
        mean_z = s1 / n
        cov_z = s2 / n - torch.outer(mean_z, mean_z)
        mean_x = (mean_z @ p.T) * self.scale + self.shift
        cov_x = (p @ cov_z @ p.T) * torch.outer(self.scale, self.scale)
        cov_x = 0.5 * (cov_x + cov_x.T)
        if standardize:
            std = torch.diagonal(cov_x).clamp_min(0.0).sqrt()
            ok = torch.isfinite(std) & (std > 1e-12 * mean_x.abs().clamp_min(1e-300))
            shift, scale = mean_x, torch.where(ok, std, torch.ones_like(std))
        else:
            shift, scale = self.shift.clone(), self.scale.clone()
        proj = None
        if self.projection is not None:
            cov_u = cov_x / torch.outer(scale, scale)
            evals, evecs = torch.linalg.eigh(0.5 * (cov_u + cov_u.T))
            proj = principal_axes(evals.flip(0), evecs.flip(1), n, ties)
        p_new = eye if proj is None else proj
        a = (p.T * (self.scale / scale)) @ p_new
        b = ((self.shift - shift) / scale) @ p_new
        return FeatureMap(shift, scale, proj), a, b

    @property
    def out_dim(self) -> int:
        return self.shift.shape[0] if self.projection is None else self.projection.shape[1]

    def transform(self, x: Tensor) -> Tensor:
        z = (x - self.shift) / self.scale
        return z if self.projection is None else z @ self.projection

    def inverse_mean(self, m: Tensor) -> Tensor:
        """Map model-space means back to input space."""
        z = m if self.projection is None else m @ self.projection.T
        return z * self.scale + self.shift

    def inverse_variance(self, v: Tensor) -> Tensor:
        """Map model-space diagonal variances to input-space diagonal variances."""
        z = v if self.projection is None else v @ (self.projection.T**2)
        return z * self.scale**2

    def log_det(self) -> float:
        """``log |dz/dx|`` of the standardisation (projection excluded)."""
        return float(-torch.log(self.scale).sum())

    def state(self) -> dict[str, Tensor]:
        d = {"shift": self.shift.cpu().clone(), "scale": self.scale.cpu().clone()}
        if self.projection is not None:
            d["projection"] = self.projection.cpu().clone()
        return d

    @classmethod
    def from_state(cls, d: dict[str, Tensor], device) -> FeatureMap:
        p = d.get("projection")
        return cls(d["shift"].to(device, torch.float64), d["scale"].to(device, torch.float64),
                   None if p is None else p.to(device, torch.float64))
