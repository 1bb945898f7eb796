"""Birth, merge and delete moves on the state of a fit, and the record of accepted moves.

Every proposal here builds a complete, valid ``q(z)`` (or a lower bound on its entropy), so
it is judged by the exact ELBO and kept only when the ELBO rises. The moves work on a
:class:`FitState` (the memos without data, the batches with data, the component ids) under
:class:`MoveRules` (the prior, the concentration and the options of :class:`~dell_rl.dpmm.DPMM`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from functools import partial
from typing import NamedTuple

import torch
from torch import Tensor

from dell_rl.dpmm.kmeans import kmeans, sq_distances
from dell_rl.dpmm.posterior import alloc_elbo, elbo, global_step, local_logits, local_terms
from dell_rl.dpmm.prior import NormalGammaPrior, ng_log_normalizer
from dell_rl.dpmm.stats import Stats, entropy_correction, summed
from dell_rl.dpmm.valley import child_groups

__all__ = [
    "Accepted",
    "Batch",
    "FitState",
    "Move",
    "MoveRules",
    "best_order",
    "births",
    "deletes",
    "merge_pair_gains",
    "merges",
    "raises",
    "restricted_split",
]

#: frames' worth of a finished task's mass that makes a component "frozen" for ``merge_frozen``
_FROZEN_MASS = 0.5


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


class Accepted(NamedTuple):
    """A move as accepted by :func:`births`, :func:`merges` or :func:`deletes` (see :class:`Move`)."""

    kind: str
    gain: float
    elbo: float
    ids: list[int]


@dataclass
class Batch:
    """One memo batch of a fit: rows ``z`` (``z2 = z**2``), responsibilities ``r``, statistics."""

    z: Tensor
    z2: Tensor
    r: Tensor
    stats: Stats

    @classmethod
    def of(cls, z: Tensor, z2: Tensor, r: Tensor) -> Batch:
        return cls(z, z2, r, Stats.from_resp(z, z2, r))


@dataclass
class FitState:
    """The memos, the batches of the running fit and the component ids (in model order).

    ``frozen`` and ``task`` are the stored memos; during a fit the present ones are the memos
    without data (``DPMM.fit`` clears ``task`` while it rebuilds it from the batches).
    ``batches`` is empty outside a fit, so :meth:`total` is then the stored memos' total.

    >>> st = FitState(frozen=Stats.zeros(2, 3, "cpu"), ids=[0, 1], next_id=2)
    >>> st.map_memos(partial(Stats.append, n=1))
    >>> st.ids += st.new_ids(1)
    >>> [m.K for m in st.memos()], st.ids
    ([3], [0, 1, 2])
    """

    frozen: Stats | None = None
    task: Stats | None = None
    ids: list[int] = field(default_factory=list)
    next_id: int = 0
    batches: list[Batch] = field(default_factory=list)

    @property
    def K(self) -> int:
        return len(self.ids)

    def memos(self) -> list[Stats]:
        return [m for m in (self.frozen, self.task) if m is not None]

    def map_memos(self, fn: Callable[[Stats], Stats]) -> None:
        """Replace every present memo ``m`` by ``fn(m)``."""
        if self.frozen is not None:
            self.frozen = fn(self.frozen)
        if self.task is not None:
            self.task = fn(self.task)

    def total(self) -> Stats:
        return summed(self.memos() + [b.stats for b in self.batches])

    def batch_total(self) -> Stats:
        return summed([b.stats for b in self.batches])

    def new_ids(self, n: int) -> list[int]:
        out = list(range(self.next_id, self.next_id + n))
        self.next_id += n
        return out

    def permute(self, perm: Tensor | None) -> None:
        """Components in the order ``perm`` (``None``: as they are)."""
        if perm is None:
            return
        self.map_memos(partial(Stats.select, idx=perm))
        for b in self.batches:
            b.r = b.r[:, perm]
            b.stats = b.stats.select(perm)
        self.ids = [self.ids[i] for i in perm.tolist()]

    def sort(self, gamma0: float) -> None:
        """Components in the order that maximises the stick term (largest first)."""
        self.permute(best_order(self.total().N, gamma0)[0])

    def _snapshot(self) -> tuple:
        return self.frozen, self.task, [(b.r, b.stats) for b in self.batches]

    def _restore(self, snap: tuple) -> None:
        self.frozen, self.task, batches = snap
        self._set_batches(batches)

    def _set_batches(self, batches: list[tuple[Tensor, Stats]]) -> None:
        for b, (r, s) in zip(self.batches, batches, strict=True):
            b.r, b.stats = r, s


@dataclass(frozen=True)
class MoveRules:
    """The model the moves are judged under and the options that bound them (see ``DPMM``)."""

    prior: NormalGammaPrior
    gamma0: float
    generator: torch.Generator
    max_components: int
    birth_children: int
    births_per_lap: int
    min_birth_size: int
    split_valley: float | None
    merge_frozen: bool

    def elbo(self, total: Stats) -> float:
        return float(elbo(total, self.prior, self.gamma0))

    def elbo_best_order(self, total: Stats) -> tuple[float, Tensor | None]:
        """The ELBO with the components in their best order (:func:`best_order`), and that order."""
        perm, alloc = best_order(total.N, self.gamma0)
        return self.elbo(total) - float(alloc_elbo(total.N, self.gamma0)) + alloc, perm


def raises(new: float, cur: float) -> bool:
    """A move is accepted only when it raises the ELBO by more than float64 rounding.

    The ELBO is a sum of terms up to ~1e9 while rounding is ~1e-16 of it per term: without the
    margin a proposal that changes nothing (an empty child) could pass with a gain of 0.

    >>> raises(1e9 + 1.0, 1e9), raises(1e9 + 1e-3, 1e9)
    (True, False)
    """
    return new > cur + 1e-10 * abs(cur) + 1e-9


def best_order(n: Tensor, gamma0: float) -> tuple[Tensor | None, float]:
    """Permutation (or None for identity) maximising the stick term of counts ``n``, and that term.

    >>> import torch
    >>> best_order(torch.tensor([1.0, 5.0], dtype=torch.float64), 1.0)[0].tolist()
    [1, 0]
    """
    base = float(alloc_elbo(n, gamma0))
    perm = torch.sort(n, descending=True, stable=True).indices
    if bool((perm == torch.arange(n.shape[0], device=n.device)).all()):
        return None, base
    val = float(alloc_elbo(n[perm], gamma0))
    return (perm, val) if val > base else (None, base)


# ---------------------------------------------------------------------------------- births
def births(st: FitState, rules: MoveRules, fail: dict[int, float]) -> tuple[list[Accepted], bool]:
    """Try to split the heaviest components of the batches (``births_per_lap`` of them).

    ``fail`` maps a component id to its batch mass when its last birth failed; it is not
    tried again until that mass changes by 10 %. Returns the accepted births and whether
    candidates were left untried.
    """
    act = st.batch_total()
    cands = []
    for k in torch.argsort(act.N, descending=True).tolist():
        nk = float(act.N[k])
        if nk < rules.min_birth_size:
            break
        f = fail.get(st.ids[k])
        if f is not None and 0.9 * f <= nk <= 1.1 * f:
            continue
        cands.append(st.ids[k])
    if not cands:
        return [], False
    tried = cands[: rules.births_per_lap]
    cur = rules.elbo(st.total())
    out = []
    for cid in tried:
        room = rules.max_components - st.K
        if room < 1:
            break
        k = st.ids.index(cid)
        n_children = min(rules.birth_children, room + 1)
        res = _birth(st, rules, k, n_children, cur)
        if res is None and n_children > 2:
            res = _birth(st, rules, k, 2, cur)  # the many-children split lost: try two
        if res is None:
            fail[cid] = float(st.batch_total().N[k])
            continue
        perm, n_new = res
        children = st.new_ids(n_new)
        st.ids += children
        st.permute(perm)
        new = rules.elbo(st.total())
        out.append(Accepted("birth", new - cur, new, [cid] + children))
        cur = new
    return out, len(cands) > len(tried)


def _birth(st: FitState, rules: MoveRules, k: int, n_children: int, cur: float,
           ) -> tuple[Tensor | None, int] | None:
    """Install a split of component ``k`` if it raises the ELBO above ``cur``.

    Returns the best order of the components and the number of new ones (appended), or
    ``None`` (nothing changed) when the split is refused or does not split.
    """
    split = _split(st, rules, k, n_children)
    if split is None:
        return None
    rows, s = split
    n_new = s.shape[1] - 1
    batches = [_birth_batch(b, k, idx, sb) for b, idx, sb in
               zip(st.batches, rows, s.split([idx.numel() for idx in rows]), strict=True)]
    ok, perm = _attempt(st, rules, cur, partial(Stats.append, n=n_new), batches)
    return (perm, n_new) if ok else None


def _split(st: FitState, rules: MoveRules, k: int, n_children: int,
           ) -> tuple[list[Tensor], Tensor] | None:
    """Rows of each batch that component ``k`` holds and their split ``s [n, J]`` (``J >= 2``).

    The children come from :func:`restricted_split`, then are joined where no density valley
    separates them (:func:`~dell_rl.dpmm.valley.child_groups`); ``None`` when fewer than two
    are left or ``k`` holds too little of the batches.
    """
    rows = [(b.r[:, k] > 1e-6).nonzero().squeeze(1) for b in st.batches]
    x = torch.cat([b.z[idx] for b, idx in zip(st.batches, rows, strict=True)])
    x2 = torch.cat([b.z2[idx] for b, idx in zip(st.batches, rows, strict=True)])
    w = torch.cat([b.r[idx, k] for b, idx in zip(st.batches, rows, strict=True)])
    if float(w.sum()) < rules.min_birth_size:
        return None
    fixed0 = first = None
    memos = st.memos()
    if memos:
        fs = summed(memos)
        if float(fs.N[k]) > 1e-8:
            fixed0 = Stats(fs.N[k], fs.Sx[k], fs.Sxx[k], fs.H[k])
            first = fs.Sx[k] / fs.N[k]
    s = restricted_split(x, x2, w, rules.prior, rules.gamma0, n_children, rules.generator,
                         fixed0=fixed0, first=first)
    j = s.shape[1]
    if j >= 2 and rules.split_valley is not None:
        group = child_groups(x, w, s, rules.split_valley, fixed0=fixed0, generator=rules.generator)
        j = int(group.max()) + 1
        if j < s.shape[1]:
            s = s @ torch.nn.functional.one_hot(group.to(s.device), j).to(s.dtype)
    return (rows, s) if j >= 2 else None


def _birth_batch(b: Batch, k: int, idx: Tensor, s: Tensor) -> tuple[Tensor, Stats]:
    """Batch ``b`` with the mass of ``k`` on rows ``idx`` shared as ``s``: child 0 stays ``k``."""
    kb, n_new = b.r.shape[1], s.shape[1] - 1
    r = torch.cat([b.r, b.r.new_zeros(b.r.shape[0], n_new)], 1)
    wk = b.r[idx, k][:, None]
    r[idx, k] = (wk * s[:, :1]).squeeze(1)
    r[idx, kb:] = wk * s[:, 1:]
    return r, _row_update(b, idx, r[idx], n_new)


# ---------------------------------------------------------------------------------- merges
def merges(st: FitState, rules: MoveRules) -> list[Accepted]:
    """Merge the pairs whose estimated gain (:func:`merge_pair_gains`) is highest, each once."""
    if st.K < 2:
        return []
    total = st.total()
    used: set[int] = set()
    cur = rules.elbo(total)
    out = []
    for a_id, b_id in _merge_pairs(st, rules, total):
        if a_id in used or b_id in used:
            continue
        ja, jb = st.ids.index(a_id), st.ids.index(b_id)
        if not rules.merge_frozen and _holds_frozen(st.frozen, ja, jb):
            continue
        # the older id lives on (ids only grow): an old task's anchor that absorbs a newer
        # component keeps its identity, and its drift is measured against its birth
        keep, gone = (ja, jb) if a_id < b_id else (jb, ja)
        kept_id, gone_id = st.ids[keep], st.ids[gone]
        batches = [_merged_batch(b, keep, gone) for b in st.batches]
        new = _removal(st, rules, cur, gone, partial(Stats.merged, j=keep, k=gone), batches)
        if new is not None:
            out.append(Accepted("merge", new - cur, new, [kept_id, gone_id]))
            cur = new
            used.update((a_id, b_id))
    return out


def _merge_pairs(st: FitState, rules: MoveRules, total: Stats) -> list[tuple[int, int]]:
    """Id pairs with a positive estimated merge gain, best first (at most ``max(8, 3 K)``)."""
    k = total.K
    c = torch.zeros(k, k, dtype=torch.float64, device=total.N.device)
    for m in st.memos():
        if m.C is not None:
            c += m.C
    for b in st.batches:
        c += entropy_correction(b.r)
    flat = merge_pair_gains(total, c, rules.prior, rules.gamma0).flatten()
    vals, idx = flat.topk(min(flat.numel(), max(8, 3 * k)))
    return [(st.ids[i // k], st.ids[i % k]) for v, i in zip(vals.tolist(), idx.tolist(), strict=True)
            if v > 0.0]


def _holds_frozen(frozen: Stats | None, *rows: int) -> bool:
    """Whether any of these components holds statistics of a finished task."""
    return frozen is not None and any(float(frozen.N[j]) > _FROZEN_MASS for j in rows)


def _merged_batch(b: Batch, keep: int, gone: int) -> tuple[Tensor, Stats]:
    """Batch ``b`` with component ``gone`` merged into ``keep`` (exact entropy of the merged one)."""
    r = b.r.clone()
    r[:, keep] += r[:, gone]
    r = torch.cat([r[:, :gone], r[:, gone + 1:]], 1)
    kk = keep if keep < gone else keep - 1
    stats = b.stats.merged(keep, gone)
    stats.H[kk] = -torch.special.xlogy(r[:, kk], r[:, kk]).sum()
    return r, stats


# ---------------------------------------------------------------------------------- deletes
def deletes(st: FitState, rules: MoveRules) -> list[Accepted]:
    """Delete up to four light components without memo mass, their rows going to the others."""
    if st.K < 2 or not st.batches:
        return []
    act = st.batch_total()
    memos = st.memos()
    fixed_n = summed(memos).N if memos else torch.zeros_like(act.N)
    limit = max(float(rules.min_birth_size), 0.02 * float(act.N.sum()))
    cand = sorted((float(act.N[i]), st.ids[i]) for i in range(act.K)
                  if float(fixed_n[i]) < 1e-8 and float(act.N[i]) < limit)
    cur = rules.elbo(st.total())
    out = []
    for _, cid in cand[:4]:
        if st.K < 2:
            break
        k = st.ids.index(cid)
        terms = local_terms(global_step(st.total(), rules.prior, rules.gamma0))
        const = terms.const.clone()
        const[k] = float("-inf")
        terms = terms._replace(const=const)
        keep = torch.tensor([i for i in range(st.K) if i != k], device=act.N.device)
        batches = [_deleted_batch(b, k, keep, terms) for b in st.batches]
        new = _removal(st, rules, cur, k, partial(Stats.select, idx=keep), batches)
        if new is not None:
            out.append(Accepted("delete", new - cur, new, [cid]))
            cur = new
    return out


def _deleted_batch(b: Batch, k: int, keep: Tensor, terms) -> tuple[Tensor, Stats]:
    """Batch ``b`` without component ``k``: its rows' share of ``k`` spread by ``terms``."""
    r = b.r.clone()
    rows = (r[:, k] > 0).nonzero().squeeze(1)
    stats = b.stats
    if rows.numel():
        soft = torch.softmax(local_logits(b.z[rows], b.z2[rows], terms), 1)
        r[rows] += r[rows, k: k + 1] * soft
        r[rows, k] = 0.0
        stats = _row_update(b, rows, r[rows], 0)
    return r[:, keep], stats.select(keep)


# ---------------------------------------------------------------------------------- shared
def _attempt(st: FitState, rules: MoveRules, cur: float, memo_fn: Callable[[Stats], Stats],
             batches: list[tuple[Tensor, Stats]]) -> tuple[bool, Tensor | None]:
    """Install a proposal (memos mapped by ``memo_fn``, new batch assignments) and judge it.

    Kept when its ELBO in the best order raises ``cur``: returns ``(True, order)``; else the
    state is restored and ``(False, None)`` returned.
    """
    snap = st._snapshot()
    st.map_memos(memo_fn)
    st._set_batches(batches)
    new, perm = rules.elbo_best_order(st.total())
    if raises(new, cur):
        return True, perm
    st._restore(snap)
    return False, None


def _removal(st: FitState, rules: MoveRules, cur: float, removed: int,
             memo_fn: Callable[[Stats], Stats], batches: list[tuple[Tensor, Stats]]) -> float | None:
    """A merge or delete that drops component ``removed``: the new ELBO if kept, else ``None``."""
    ok, perm = _attempt(st, rules, cur, memo_fn, batches)
    if not ok:
        return None
    del st.ids[removed]
    st.permute(perm)
    return rules.elbo(st.total())


def _row_update(b: Batch, rows: Tensor, r_rows: Tensor, n_new: int) -> Stats:
    """Batch statistics after replacing the responsibilities of ``rows`` by ``r_rows``.

    ``r_rows`` may have ``n_new`` extra columns at the end. Only the changed rows are touched.
    """
    old = b.r[rows]
    if n_new:
        old = torch.cat([old, old.new_zeros(old.shape[0], n_new)], 1)
    zr, z2r = b.z[rows], b.z2[rows]
    st = b.stats.append(n_new) if n_new else b.stats.clone()
    add, sub = Stats.from_resp(zr, z2r, r_rows), Stats.from_resp(zr, z2r, old)
    st.N += add.N - sub.N
    st.Sx += add.Sx - sub.Sx
    st.Sxx += add.Sxx - sub.Sxx
    st.H += add.H - sub.H
    return st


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
