"""The Normal-Gamma base measure of the mixture (the diagonal case of a Normal-Wishart).

Per component ``k`` and dimension ``d``::

    lambda_kd ~ Gamma(nu0 / 2, rate=beta0_d / 2)
    mu_kd | lambda_kd ~ Normal(m0_d, 1 / (kappa0 * lambda_kd))

so ``beta0_d / nu0`` is the prior guess of a component's variance along ``d``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["NormalGammaPrior", "estimate_within_variance", "ng_log_normalizer"]

LOG2 = math.log(2.0)
LOG2PI = math.log(2.0 * math.pi)


def ng_log_normalizer(nu: Tensor, kappa: Tensor, beta: Tensor) -> Tensor:
    """Log normaliser ``c`` of independent Normal-Gamma factors, summed over dimensions.

    ``nu`` and ``kappa`` have shape ``[K]`` (or are 0-d), ``beta`` has shape ``[..., K, D]``
    (or ``[D]``); the result has the batch shape of ``beta`` without its last dimension.

    >>> import torch
    >>> c = ng_log_normalizer(torch.tensor(3.0), torch.tensor(1.0), torch.ones(2))
    >>> c.shape
    torch.Size([])
    """
    d = beta.shape[-1]
    return (
        -0.5 * d * LOG2PI
        - 0.5 * d * nu * LOG2
        - d * torch.special.gammaln(0.5 * nu)
        + 0.5 * d * torch.log(kappa)
        + 0.5 * nu * torch.log(beta).sum(-1)
    )


@dataclass
class NormalGammaPrior:
    """Normal-Gamma hyper-parameters ``(m0, kappa0, nu0, beta0)`` in float64.

    >>> import torch
    >>> prior = NormalGammaPrior.from_variance(torch.full((3,), 0.5), kappa=1e-3, nu=3.0)
    >>> prior.beta.tolist()
    [1.5, 1.5, 1.5]
    """

    mean: Tensor
    kappa: float
    nu: float
    beta: Tensor

    @classmethod
    def from_variance(
        cls, variance: Tensor, kappa: float, nu: float, mean: Tensor | None = None
    ) -> NormalGammaPrior:
        """Prior whose expected component variance is ``variance`` (``beta0 = nu0 * variance``)."""
        variance = variance.to(torch.float64)
        if mean is None:
            mean = torch.zeros_like(variance)
        return cls(mean=mean.to(torch.float64), kappa=float(kappa), nu=float(nu), beta=nu * variance)

    @property
    def log_normalizer(self) -> Tensor:
        """``c(prior)``, a 0-d float64 tensor."""
        t = self.beta.new_tensor
        return ng_log_normalizer(t(self.nu), t(self.kappa), self.beta)

    def affine(self, a: Tensor, b: Tensor) -> NormalGammaPrior:
        """The same belief after the change of features ``z -> z @ a + b`` (diagonal kept).

        The prior mean moves with the features and the expected component covariance
        ``diag(beta0 / nu0)`` becomes ``a^T diag(beta0 / nu0) a``, of which the diagonal is kept
        (exact for a scaling, the closest diagonal for a rotation). Without this, a prior fixed
        in the first task's units means something else after :meth:`FeatureMap.refit`.

        >>> import torch
        >>> p = NormalGammaPrior.from_variance(torch.tensor([1.0, 4.0]), kappa=1e-3, nu=3.0)
        >>> p.affine(torch.diag(torch.tensor([2.0, 0.5], dtype=torch.float64)),
        ...          torch.zeros(2, dtype=torch.float64)).beta.tolist()
        [12.0, 3.0]
        """
        var = self.beta / self.nu
        return NormalGammaPrior(self.mean @ a + b, self.kappa, self.nu,
                                self.nu * (a * a * var[:, None]).sum(0))

    def to(self, device: torch.device | str) -> NormalGammaPrior:
        return NormalGammaPrior(self.mean.to(device), self.kappa, self.nu, self.beta.to(device))


def estimate_within_variance(
    z: Tensor, generator: torch.Generator, n_clusters: int = 16, max_points: int = 4000,
    floor: float = 1e-6,
) -> Tensor:
    """Per-dimension within-cluster variance of ``z`` from a quick k-means on a subsample.

    Used to set ``beta0`` when the user gives no prior variance. Falls back to ones when there
    are too few distinct points. Always finite and at least ``floor``.

    >>> import torch
    >>> g = torch.Generator().manual_seed(0)
    >>> z = torch.cat([torch.randn(200, 2) * 0.1, torch.randn(200, 2) * 0.1 + 5]).double()
    >>> v = estimate_within_variance(z, g, n_clusters=2)
    >>> bool((v < 0.05).all())
    True
    """
    from dell_rl.dpmm.kmeans import kmeans

    n, d = z.shape
    if n < 4:
        return torch.ones(d, dtype=torch.float64, device=z.device)
    if n > max_points:
        idx = torch.randperm(n, generator=generator)[:max_points].to(z.device)
        z = z[idx]
        n = max_points
    k = max(1, min(n_clusters, n // 4))
    centers, labels = kmeans(z, k, generator, n_iter=10)
    resid = (z - centers[labels]) ** 2
    var = resid.mean(0)
    if not bool(torch.isfinite(var).all()) or float(var.max()) <= 0.0:
        return torch.ones(d, dtype=torch.float64, device=z.device)
    # a dimension that is constant inside every cluster borrows a small share of the others
    return var.clamp_min(max(floor, 1e-3 * float(var.mean())))
