"""Feature scaling fixed by the first task, and an optional PCA projection, kept in the state.

Re-standardising on a later task would silently move every frozen summary of the past, so the
map is fitted once (on the first data the model sees) and never changes afterwards.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["FeatureMap"]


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
        standardize: bool = True, max_pca_points: int = 5000,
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
            _, _, vh = torch.linalg.svd(z, full_matrices=False)
            proj = vh[:projection_dim].T.contiguous()
            if proj.shape[1] < projection_dim:  # fewer rows than requested: random complement
                extra = torch.randn(d, projection_dim - proj.shape[1], generator=generator,
                                    dtype=x.dtype).to(x.device)
                extra -= proj @ (proj.T @ extra)
                q, _ = torch.linalg.qr(extra)
                proj = torch.cat([proj, q], 1)
        return cls(shift, scale, proj)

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
