"""Birth, merge and delete proposals, and the record of accepted moves.

Every proposal here builds a complete, valid ``q(z)`` (or a lower bound on its entropy), so
the mixture judges it by the exact ELBO and accepts it only when the ELBO rises.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import Tensor

from dell_rl.dpmm.kmeans import kmeans, sq_distances
from dell_rl.dpmm.posterior import alloc_elbo, global_step, local_logits, local_terms
from dell_rl.dpmm.prior import NormalGammaPrior, ng_log_normalizer
from dell_rl.dpmm.stats import Stats

__all__ = ["Move", "merge_pair_gains", "restricted_split"]


@dataclass(frozen=True)
class Move:
    """One accepted move: ``kind`` in {"birth", "merge", "delete"}.

    ``ids``: birth ``(parent, *children)``, merge ``(kept, absorbed)``, delete ``(removed,)``.
    ``gain`` is the ELBO after minus the ELBO before (always > 0 for accepted moves).
    """

    kind: str
    lap: int
    task: int
    gain: float
    elbo: float
    ids: tuple[int, ...]

    def as_dict(self) -> dict:
        d = asdict(self)
        d["ids"] = list(self.ids)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Move:
        return cls(str(d["kind"]), int(d["lap"]), int(d["task"]), float(d["gain"]),
                   float(d["elbo"]), tuple(int(i) for i in d["ids"]))


def restricted_split(
    x: Tensor, x2: Tensor, w: Tensor, prior: NormalGammaPrior, gamma0: float, n_children: int,
    generator: torch.Generator, fixed0: Stats | None = None, first: Tensor | None = None,
    n_iter: int = 12, max_seed_points: int = 2000, min_child_mass: float = 1.0,
) -> Tensor:
    """Split the mass ``w`` of one component over up to ``n_children`` children.

    Seeds by weighted k-means on a subsample (``first`` pins child 0's seed, e.g. the mean of
    the parent's frozen past), then runs a restricted variational EM in which only the
    children compete for the rows. Child 0 also carries ``fixed0`` (the parent's statistics
    from memos without data), so a past component keeps its identity through a birth.

    Returns ``s [n, J]`` (rows sum to one), ``J <= n_children``; ``J == 1`` means no split.

    >>> import torch
    >>> from dell_rl.dpmm.prior import NormalGammaPrior
    >>> g = torch.Generator().manual_seed(0)
    >>> x = torch.cat([torch.randn(50, 2) * 0.1, torch.randn(50, 2) * 0.1 + 3]).double()
    >>> prior = NormalGammaPrior.from_variance(torch.full((2,), 0.01), kappa=1e-3, nu=3.0)
    >>> s = restricted_split(x, x * x, torch.ones(100, dtype=torch.float64), prior, 1.0, 2, g)
    >>> s.shape, bool((s.argmax(1)[:50] != s.argmax(1)[50:].mode().values).all())
    (torch.Size([100, 2]), True)
    """
    n = x.shape[0]
    if n == 0 or n_children < 2:
        return torch.ones(n, 1, dtype=x.dtype, device=x.device)
    if n > max_seed_points:
        p = (w / w.sum()).cpu()
        sub = torch.multinomial(p, max_seed_points, replacement=False, generator=generator)
        sub = sub.to(x.device)
        xs, ws = x[sub], w[sub]
    else:
        xs, ws = x, w
    centers, _ = kmeans(xs, n_children, generator, n_iter=5, weights=ws, first=first)
    if centers.shape[0] < 2:
        return torch.ones(n, 1, dtype=x.dtype, device=x.device)
    lab = sq_distances(x, centers).argmin(1)
    s = torch.zeros(n, centers.shape[0], dtype=x.dtype, device=x.device)
    s.scatter_(1, lab[:, None], 1.0)
    for _ in range(n_iter):
        ws_ = s * w[:, None]
        st = Stats(ws_.sum(0), ws_.T @ x, ws_.T @ x2, torch.zeros(s.shape[1], dtype=x.dtype,
                                                                  device=x.device))
        if fixed0 is not None:
            st.N[0] += fixed0.N
            st.Sx[0] += fixed0.Sx
            st.Sxx[0] += fixed0.Sxx
        keep = st.N >= min_child_mass
        keep[0] = True
        if not bool(keep.all()):
            idx = keep.nonzero().squeeze(1)
            st, s = st.select(idx), s[:, idx]
            if s.shape[1] < 2:
                return torch.ones(n, 1, dtype=x.dtype, device=x.device)
        post = global_step(st, prior, gamma0)
        s_new = torch.softmax(local_logits(x, x2, local_terms(post)), 1)
        done = bool((s_new - s).abs().max() < 1e-6)
        s = s_new
        if done:
            break
    mass = (s * w[:, None]).sum(0)
    if fixed0 is not None:
        mass[0] += fixed0.N
    keep = mass >= min_child_mass
    keep[0] = True
    s = s[:, keep]
    return s / s.sum(1, keepdim=True)


def merge_pair_gains(total: Stats, c_total: Tensor, prior: NormalGammaPrior, gamma0: float,
                     max_elems: int = 2**23) -> Tensor:
    """ELBO change of merging each pair ``(j, k)``, ``j < k`` (``-inf`` elsewhere).

    Data and stick terms are exact (sticks in decreasing-size order after the merge);
    ``c_total`` is the pairwise entropy loss (exact or an upper bound).
    """
    k, d = total.Sx.shape
    out = torch.full((k, k), float("-inf"), dtype=torch.float64, device=total.N.device)
    if k < 2:
        return out
    post = global_step(total, prior, 1.0)
    ck = ng_log_normalizer(post.nu, post.kappa, post.beta)
    c0 = prior.log_normalizer
    rows = max(1, max_elems // max(1, k * d))
    for j0 in range(0, k, rows):
        j1 = min(k, j0 + rows)
        n = total.N[j0:j1, None] + total.N[None, :]
        sx = total.Sx[j0:j1, None, :] + total.Sx[None, :, :]
        sxx = total.Sxx[j0:j1, None, :] + total.Sxx[None, :, :]
        n = n.clamp_min(0.0)
        kap = prior.kappa + n
        nu = prior.nu + n
        m = (prior.kappa * prior.mean + sx) / kap[..., None]
        beta = prior.beta + sxx + prior.kappa * prior.mean**2 - kap[..., None] * m**2
        beta = torch.maximum(beta, prior.beta.expand_as(beta))
        cm = ng_log_normalizer(nu, kap, beta)
        g = -c0 - cm + ck[j0:j1, None] + ck[None, :] - c_total[j0:j1]
        out[j0:j1] = g
    tri = torch.triu(torch.ones(k, k, dtype=torch.bool, device=out.device), diagonal=1)
    # stick-breaking term of every merged configuration, sorted by size
    jj, kk = tri.nonzero(as_tuple=True)
    n = total.N.clamp_min(0.0).expand(jj.numel(), k).clone()
    n[torch.arange(jj.numel(), device=n.device), jj] += total.N[kk]
    n[torch.arange(jj.numel(), device=n.device), kk] = -1.0
    n = torch.sort(n, dim=1, descending=True).values[:, :-1]
    cur = alloc_elbo(torch.sort(total.N, descending=True).values, gamma0)
    out[jj, kk] += alloc_elbo(n, gamma0) - cur
    return torch.where(tri, out, torch.full_like(out, float("-inf")))
