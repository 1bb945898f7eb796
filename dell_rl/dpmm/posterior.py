"""Variational updates of the DP mixture: global step, local step, ELBO (Hughes & Sudderth 2013).

Sticks ``v_k ~ Beta(1, gamma0)``, ``q(v_k) = Beta(a_k, b_k)``; components Normal-Gamma
(:mod:`dell_rl.dpmm.prior`). All of it is float64 matrix work over components and rows.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from dell_rl.dpmm.prior import LOG2PI, NormalGammaPrior, ng_log_normalizer
from dell_rl.dpmm.stats import Stats

__all__ = [
    "LocalTerms",
    "Posterior",
    "alloc_elbo",
    "elbo",
    "expected_log_pi",
    "expected_pi",
    "global_step",
    "local_logits",
    "local_terms",
]


class Posterior(NamedTuple):
    """Optimal ``q(theta)`` and ``q(v)`` for given total statistics."""

    kappa: Tensor  # [K]
    nu: Tensor  # [K]
    mean: Tensor  # [K, D]
    beta: Tensor  # [K, D]
    a: Tensor  # [K]
    b: Tensor  # [K]


class LocalTerms(NamedTuple):
    """What the local step needs, precomputed once per global step."""

    const: Tensor  # [K]
    w1: Tensor  # [K, D]   E[lambda] * m
    prec: Tensor  # [K, D]   E[lambda]


def global_step(stats: Stats, prior: NormalGammaPrior, gamma0: float) -> Posterior:
    """Closed-form optimal global factors given total statistics.

    >>> import torch
    >>> from dell_rl.dpmm.prior import NormalGammaPrior
    >>> prior = NormalGammaPrior.from_variance(torch.ones(2), kappa=1e-3, nu=3.0)
    >>> s = Stats.zeros(3, 2, "cpu")
    >>> global_step(s, prior, 1.0).nu.tolist()
    [3.0, 3.0, 3.0]
    """
    n = stats.N.clamp_min(0.0)
    kappa = prior.kappa + n
    nu = prior.nu + n
    mean = (prior.kappa * prior.mean + stats.Sx) / kappa[:, None]
    beta = prior.beta + stats.Sxx + prior.kappa * prior.mean**2 - kappa[:, None] * mean**2
    # mathematically beta >= beta0 (it adds a weighted scatter); the clamp removes cancellation
    beta = torch.maximum(beta, prior.beta.expand_as(beta))
    return Posterior(kappa, nu, mean, beta, *stick_posterior(n, gamma0))


def stick_posterior(n: Tensor, gamma0: float) -> tuple[Tensor, Tensor]:
    """``Beta(a_k, b_k)`` of the stick ``v_k`` for counts ``n [..., K]`` in model order:
    ``a_k = 1 + n_k``, ``b_k = gamma0 + sum_{j>k} n_j``.

    >>> import torch
    >>> a, b = stick_posterior(torch.tensor([3.0, 1.0, 0.0]), 2.0)
    >>> a.tolist(), b.tolist()
    ([4.0, 2.0, 1.0], [3.0, 2.0, 2.0])
    """
    return 1.0 + n, gamma0 + (n.flip(-1).cumsum(-1).flip(-1) - n)


def expected_log_pi(a: Tensor, b: Tensor) -> Tensor:
    """``E[log pi_k] = E log v_k + sum_{j<k} E log(1 - v_j)``."""
    dab = torch.special.digamma(a + b)
    elog1mv = torch.special.digamma(b) - dab
    return torch.special.digamma(a) - dab + torch.cumsum(elog1mv, 0) - elog1mv


def expected_pi(a: Tensor, b: Tensor) -> Tensor:
    """``E[pi_k] = E[v_k] prod_{j<k} E[1 - v_j]``: the mean weights of the truncated sticks.

    >>> import torch
    >>> w = expected_pi(torch.tensor([1.0, 1.0]), torch.tensor([1.0, 1.0]))
    >>> [round(v, 6) for v in w.tolist()]
    [0.5, 0.25]
    """
    frac = b / (a + b)
    return (a / (a + b)) * torch.exp(torch.cumsum(torch.log(frac), 0) - torch.log(frac))


def local_terms(post: Posterior) -> LocalTerms:
    """Per-component constants of ``E[log pi_k + log N(x | mu_k, 1/lambda_k)]``."""
    d = post.mean.shape[1]
    prec = post.nu[:, None] / post.beta
    elog_lam = torch.special.digamma(0.5 * post.nu)[:, None] - torch.log(0.5 * post.beta)
    const = (
        expected_log_pi(post.a, post.b)
        + 0.5 * elog_lam.sum(1)
        - 0.5 * d * LOG2PI
        - 0.5 * d / post.kappa
        - 0.5 * (prec * post.mean**2).sum(1)
    )
    return LocalTerms(const, prec * post.mean, prec)


def local_logits(x: Tensor, x2: Tensor, terms: LocalTerms) -> Tensor:
    """Unnormalised ``log r_nk`` for rows ``x`` (``x2 = x**2``): two matmuls, no loop."""
    return terms.const + x @ terms.w1.T - 0.5 * (x2 @ terms.prec.T)


def alloc_elbo(n: Tensor, gamma0: float) -> Tensor:
    """Stick-breaking part of the ELBO at its optimum, for counts ``n [..., K]`` in model order."""
    n = n.clamp_min(0.0)
    a, b = stick_posterior(n, gamma0)
    lg = torch.special.gammaln
    return n.shape[-1] * math.log(gamma0) - (lg(a + b) - lg(a) - lg(b)).sum(-1)


def elbo(stats: Stats, prior: NormalGammaPrior, gamma0: float, post: Posterior | None = None) -> Tensor:
    """Evidence lower bound right after a global step (0-d float64 tensor).

    ``sum_k [c0 - c_k - D N_k log(2 pi) / 2] + alloc + sum_k H_k``.
    """
    if post is None:
        post = global_step(stats, prior, gamma0)
    k, d = stats.Sx.shape
    ck = ng_log_normalizer(post.nu, post.kappa, post.beta)
    data = k * prior.log_normalizer - ck.sum() - 0.5 * d * LOG2PI * stats.N.clamp_min(0.0).sum()
    return data + alloc_elbo(stats.N, gamma0) + stats.H.sum()
