"""The DP mixture of diagonal Gaussians fitted by memoized online VB with birth/merge/delete.

Memos (see :mod:`dell_rl.dpmm.stats`):

* ``frozen``: statistics whose data is gone: finished tasks (:meth:`DPMM.end_task`) and
  streamed batches (:meth:`DPMM.partial_fit`). Their ``q(z)`` is a fixed factor of the
  variational family, so the ELBO stays a bound and their components never vanish.
* ``task``: the current task's statistics from the last :meth:`DPMM.fit`. Each call of ``fit``
  treats its ``x`` as the whole data of the current task and rebuilds this memo, one memo
  batch at a time, lap after lap (Hughes & Sudderth 2013).

Births are judged by the ELBO after a density-valley test of their children
(:mod:`dell_rl.dpmm.valley`), and the first fit of a new task starts from one component of
its own (``fresh_task``); together they keep K near the number of families (issue 18).

The feature map (standardisation, rotation) is fitted on the first data. With
``refit_features`` the frozen memo also keeps full second moments, and the first ``fit`` of
each later task refits the map on all data seen so far and carries the memo exactly into the
new space (:meth:`FeatureMap.refit`, :meth:`Stats.affine`), and the prior with it
(:meth:`NormalGammaPrior.affine`: a prior left in the first task's units collapsed the
mixture to one component, issue 18); within a fit the map never moves.
"""

from __future__ import annotations

import math
import os
from functools import partial
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from dell_rl.data.atomic import atomic_write
from dell_rl.data.safe_load import UnreadableFileError, UnsafeFileError, check_plain, load_tensors
from dell_rl.dpmm.kmeans import kmeans_pp, sq_distances
from dell_rl.dpmm.moves import Batch, FitState, Move, MoveRules, births, deletes, merges
from dell_rl.dpmm.posterior import (
    Posterior,
    elbo,
    expected_pi,
    global_step,
    local_logits,
    local_terms,
)
from dell_rl.dpmm.prior import NormalGammaPrior, estimate_within_variance
from dell_rl.dpmm.standardize import FeatureMap
from dell_rl.dpmm.stats import Stats, summed

__all__ = ["DPMM", "Components"]

_STATE_VERSION = 1


class Components(NamedTuple):
    """Active components in input space, in model order (largest first after a fit).

    ``ids`` are stable across refits and moves; ``weights`` are ``E[pi_k]``; ``variances`` are
    ``1 / E[lambda_kd]`` (diagonal); ``counts`` are soft counts over all memos.
    """

    ids: Tensor
    weights: Tensor
    means: Tensor
    variances: Tensor
    counts: Tensor


class DPMM:
    """Dirichlet-process mixture of diagonal Gaussians, memoized VB with birth/merge/delete.

    Args:
        dim: input dimension.
        gamma0: DP concentration (stick prior ``Beta(1, gamma0)``).
        kappa0: prior pseudo-count of the component means.
        nu0: prior pseudo-count of the component precisions (per dimension). ``None`` sets it
            from the first data: when ``dim <= 256``, 1% of its rows clipped to [3, 200] (a
            variance floor that keeps diagonal components from shattering large clusters
            of correlated features, e.g. trajectories, into thin pieces); above, 22
            (births in high dimensions must be able to set up components of a few hundred
            points; a Normal-Wishart's ``dim + 2`` would swamp them).
        prior_variance: expected within-component variance in standardised units (scalar or
            ``[D]``); ``None`` estimates it from the first data: ``prior_scale`` times the
            residual variance of a 16-cell k-means, capped at the data's variance per axis.
            The prior then follows every feature refit (:meth:`NormalGammaPrior.affine`).
        prior_scale: see ``prior_variance`` (the sweep in ``notes/dpmm.md``: 4 keeps the
            lifelong suite's families whole; 1 shatters curved families, 8 merges close ones).
        max_components: hard cap on the number of components.
        init_components: components seeded by k-means++ when fitting from scratch.
        births, merges, deletes: enable the moves.
        merge_frozen: merges may take a component that holds a finished task's statistics (its
            mean then moves to the posterior over old and new data). False: such components are
            never merged, so an old task's anchor only moves by its own frozen mass and the new
            data assigned to it (issue 21's deviation 5).
        birth_children: children proposed per birth; births_per_lap: targets tried per lap;
        min_birth_size: smallest current-task mass a birth target may have.
        projection_dim: optional PCA projection (fitted on the first data, kept in the state)
            applied after standardisation; ``None`` clusters the full space.
        decorrelate: rotate the standardised space onto its principal axes (a lossless PCA
            fitted on the first data) so diagonal components fit correlated features better;
            ``None`` means "when ``dim <= 256`` and there is no projection".
        axis_ties: principal axes whose eigenvalues lie within this many sampling standard
            errors of each other are tied, and turned toward the coordinate axes instead of the
            eigensolver's arbitrary rotation (:func:`~dell_rl.dpmm.standardize.principal_axes`);
            0 takes the solver's axes. Chosen on the lifelong suite's tuning cases
            (``benchmarks/dpmm_sweep.py``): 0, 1 and 3 pass all ten, 2 keeps 8 of
            ``unequal`` seed 0's 10 families. Not monotone, so the default is 1, the smallest
            swept value that settles three blobs in a row (``tests/dpmm/test_dpmm.py``).
        standardize: per-dimension standardisation fitted on the first data (and refitted at
            each later task with ``refit_features``).
        refit_features: at the first :meth:`fit` of every later task, refit the
            standardisation and the rotation on all data seen so far (the new task's rows
            and the frozen memo's moments), and carry the frozen memo exactly into the new
            space. Frozen memos then keep full second moments (``K x D x D``). A rotation
            fixed by a first task that shows only a few families leaves later families
            elongated across the axes, where diagonal components shatter them. ``None``
            means "when decorrelating and ``dim <= 64``".
        batch_size: rows per memo batch in :meth:`fit`.
        tol: relative ELBO change per lap below which a lap without moves ends the fit.
        device: where the statistics live (``"cpu"``, ``"cuda"``...).
        seed: seeds every random choice (batches, seeds of births); saved in the state.
        split_valley: a birth's children stay apart only where a density valley at most this
            deep (valley / lower peak, :mod:`dell_rl.dpmm.valley`) separates them; children
            without one are joined before the ELBO judges the birth. ``None`` lets the ELBO
            alone decide (diagonal components then cut curved families into many pieces).
        fresh_task: the first :meth:`fit` after :meth:`end_task` starts the task's rows in
            one new component, so births carve the new families out of the task's own data
            instead of from the old components that happened to absorb them.

    >>> import torch
    >>> g = torch.Generator().manual_seed(0)
    >>> x = torch.cat([torch.randn(300, 2, generator=g) + 6 * i for i in range(3)])
    >>> model = DPMM(dim=2, seed=0).fit(x)
    >>> model.n_components
    3
    >>> model.predict(x[:2]).shape
    torch.Size([2])
    """

    def __init__(
        self,
        dim: int,
        gamma0: float = 5.0,
        kappa0: float = 1e-3,
        nu0: float | None = None,
        prior_variance: float | Tensor | None = None,
        prior_scale: float = 4.0,
        max_components: int = 100,
        init_components: int = 1,
        births: bool = True,
        merges: bool = True,
        deletes: bool = True,
        merge_frozen: bool = True,
        birth_children: int = 6,
        births_per_lap: int = 8,
        min_birth_size: int = 16,
        projection_dim: int | None = None,
        decorrelate: bool | None = None,
        axis_ties: float = 1.0,
        standardize: bool = True,
        refit_features: bool | None = None,
        batch_size: int = 2048,
        tol: float = 1e-7,
        device: str | torch.device = "cpu",
        seed: int = 0,
        split_valley: float | None = 0.45,
        fresh_task: bool = True,
    ):
        if int(dim) < 1:
            raise ValueError(f"dim must be >= 1, got {dim}")
        for name, v in (("gamma0", gamma0), ("kappa0", kappa0), ("nu0", 1.0 if nu0 is None else nu0),
                        ("prior_scale", prior_scale)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive finite number, got {v!r}")
        if int(max_components) < 1:
            raise ValueError(f"max_components must be >= 1, got {max_components}")
        if projection_dim is not None and not 1 <= int(projection_dim) <= int(dim):
            raise ValueError(f"projection_dim must be in [1, dim={dim}] or None, got {projection_dim}")
        if int(batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.dim = int(dim)
        self.gamma0 = float(gamma0)
        self.kappa0 = float(kappa0)
        self.nu0 = None if nu0 is None else float(nu0)
        if isinstance(prior_variance, Tensor):
            prior_variance = prior_variance.detach().double().cpu()
        elif prior_variance is not None:
            prior_variance = float(prior_variance)
        self.prior_variance = prior_variance
        self.prior_scale = float(prior_scale)
        self.max_components = int(max_components)
        self.init_components = max(1, int(init_components))
        self.births, self.merges, self.deletes = bool(births), bool(merges), bool(deletes)
        self.merge_frozen = bool(merge_frozen)
        self.birth_children = max(2, int(birth_children))
        self.births_per_lap = int(births_per_lap)
        self.min_birth_size = int(min_birth_size)
        self.projection_dim = None if projection_dim is None else int(projection_dim)
        if decorrelate is None:
            decorrelate = self.dim <= 256 and self.projection_dim is None
        self.decorrelate = bool(decorrelate)
        if not (isinstance(axis_ties, (int, float)) and math.isfinite(axis_ties) and axis_ties >= 0):
            raise ValueError(f"axis_ties must be a finite number >= 0, got {axis_ties!r}")
        self.axis_ties = float(axis_ties)
        self.standardize = bool(standardize)
        if refit_features is None:
            refit_features = self.decorrelate and self.dim <= 64
        self.refit_features = bool(refit_features) and (
            self.projection_dim is None or self.projection_dim == self.dim)
        self.batch_size = int(batch_size)
        self.tol = float(tol)
        self.device = torch.device(device)
        self.seed = int(seed)
        if split_valley is not None and not (isinstance(split_valley, (int, float))
                                             and 0.0 < split_valley <= 1.0):
            raise ValueError(f"split_valley must be in (0, 1] or None, got {split_valley!r}")
        self.split_valley = None if split_valley is None else float(split_valley)
        self.fresh_task = bool(fresh_task)
        self._gen = torch.Generator().manual_seed(self.seed)
        self._fmap: FeatureMap | None = None
        self._prior: NormalGammaPrior | None = None
        self._fit = FitState()
        self._history: list[Move] = []
        self._trace: list[tuple[int, float]] = []
        self._lap = 0
        self._task_index = 0
        self._map_task = 0  # the task whose first fit last (re)fitted the feature map

    # ------------------------------------------------------------------ public properties
    @property
    def n_components(self) -> int:
        return self._fit.K

    @property
    def ids(self) -> Tensor:
        return torch.tensor(self._fit.ids, dtype=torch.int64)

    @property
    def history(self) -> list[Move]:
        """Accepted moves, oldest first."""
        return list(self._history)

    @property
    def elbo_trace(self) -> list[tuple[int, float]]:
        """``(lap, ELBO)`` after every lap of every fit (moves of that lap included)."""
        return list(self._trace)

    @property
    def task_index(self) -> int:
        """Number of :meth:`end_task` calls so far."""
        return self._task_index

    @property
    def is_fitted(self) -> bool:
        return self.n_components > 0

    # ------------------------------------------------------------------ input handling
    def _rows(self, x, name: str = "x", allow_empty: bool = True) -> Tensor:
        if isinstance(x, np.ndarray):
            x = torch.from_numpy(x)
        elif not isinstance(x, Tensor):
            x = torch.as_tensor(x)
        if x.is_complex() or x.dtype == torch.bool:
            raise ValueError(f"{name} must be real-valued, got dtype {x.dtype}")
        if x.ndim == 1 and x.shape[0] == self.dim:
            x = x[None]
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ValueError(f"{name} must have shape [n, {self.dim}], got {tuple(x.shape)}")
        if x.shape[0] == 0 and not allow_empty:
            raise ValueError(f"{name} is empty: fit needs at least one row")
        x = x.detach().to(device=self.device, dtype=torch.float64)
        bad = ~torch.isfinite(x).all(1)
        if bool(bad.any()):
            rows = bad.nonzero().squeeze(1)
            raise ValueError(
                f"{name} has {rows.numel()} row(s) with NaN or infinite values "
                f"(first at rows {rows[:5].tolist()}); drop or impute them before calling the DPMM"
            )
        return x

    def _z(self, x: Tensor) -> tuple[Tensor, Tensor]:
        z = self._fmap.transform(x)
        z2 = z * z
        if not bool(torch.isfinite(z2).all()):
            raise ValueError(
                "input values overflow float64 after the scaling fixed by the first task "
                "(values far outside that task's range); rescale the input"
            )
        return z, z2

    def _setup(self, x: Tensor) -> None:
        if self._fmap is not None:
            return
        pdim = self.projection_dim
        if pdim is None and self.decorrelate:
            pdim = self.dim
        self._fmap = FeatureMap.fit(x, pdim, self._gen, standardize=self.standardize, ties=self.axis_ties)
        z = self._fmap.transform(x)
        d = self._fmap.out_dim
        if self.prior_variance is None:
            # a component is expected prior_scale times broader than a k-means cell, but not
            # broader than all of the data along that axis
            est = estimate_within_variance(z, self._gen)
            total = z.var(0, unbiased=False) if z.shape[0] > 1 else est
            var = torch.maximum(est, torch.minimum(self.prior_scale * est, total))
        elif isinstance(self.prior_variance, Tensor):
            var = self.prior_variance.to(self.device).expand(d).clone()
        else:
            var = torch.full((d,), self.prior_variance, dtype=torch.float64, device=self.device)
        if not bool((var > 0).all() & torch.isfinite(var).all()):
            raise ValueError("prior_variance must be positive and finite")
        nu0 = self.nu0
        if nu0 is None:
            nu0 = float(min(max(0.01 * x.shape[0], 3.0), 200.0)) if self.dim <= 256 else 22.0
        self._prior = NormalGammaPrior.from_variance(var, kappa=self.kappa0, nu=nu0)

    def _maybe_refit_features(self, x: Tensor) -> None:
        """At a new task's first fit: refit the feature map on all data seen (see ``__init__``)."""
        fr = self._fit.frozen
        if (not self.refit_features or fr is None or fr.F is None or self._fit.task is not None
                or self._task_index <= self._map_task or not self.is_fitted):
            return
        self._map_task = self._task_index
        z, _ = self._z(x)
        n = float(fr.N.sum()) + z.shape[0]
        if n < 2:
            return
        fmap, a, b = self._fmap.refit(n, fr.Sx.sum(0) + z.sum(0), fr.F.sum(0) + z.T @ z,
                                      standardize=self.standardize, ties=self.axis_ties)
        new = fr.affine(a, b)
        if new.has_nan() or not bool(torch.isfinite(a).all() & torch.isfinite(b).all()):
            return
        self._fmap, self._fit.frozen = fmap, new
        self._prior = self._prior.affine(a, b)

    def _require_fitted(self) -> None:
        if not self.is_fitted:
            raise RuntimeError("this DPMM has no components yet: call fit() or partial_fit() first")

    # ------------------------------------------------------------------ the fitting engine
    def _rules(self) -> MoveRules:
        return MoveRules(self._prior, self.gamma0, self._gen, self.max_components,
                         self.birth_children, self.births_per_lap, self.min_birth_size,
                         self.split_valley, self.merge_frozen)

    def _pass(self) -> None:
        """One local step over the batches, each after a global step on the current total."""
        st = self._fit
        for b in st.batches:
            post = global_step(st.total(), self._prior, self.gamma0)
            b.r = torch.softmax(local_logits(b.z, b.z2, local_terms(post)), 1)
            b.stats = Stats.from_resp(b.z, b.z2, b.r)

    def _init_batches(self, z: Tensor, z2: Tensor, warm: list[Stats], fresh: bool = False,
                      ) -> None:
        """Split the rows into memo batches with first responsibilities.

        From scratch: ``init_components`` k-means++ components; ``fresh``: one new component
        takes every row; else the posterior of the ``warm`` memos assigns them.
        """
        st = self._fit
        n = z.shape[0]
        nb = max(1, math.ceil(n / self.batch_size))
        perm = torch.randperm(n, generator=self._gen).to(self.device)
        r_all = terms = None
        if self.n_components == 0:
            r_all = self._seed_components(z, perm)
        elif fresh and self.n_components < self.max_components:
            # a new task starts in one new component of its own: births carve its families
            # out of it (judged by their valleys, not spread over the old components that
            # happen to be nearest), and the next local step hands old families back
            st.ids += st.new_ids(1)
            st.map_memos(partial(Stats.append, n=1))
            r_all = torch.zeros(n, self.n_components, dtype=torch.float64, device=self.device)
            r_all[:, -1] = 1.0
        else:
            terms = local_terms(global_step(summed(warm), self._prior, self.gamma0))
        st.batches = []
        for idx in torch.tensor_split(perm, nb):
            zb, z2b = z[idx], z2[idx]
            r = r_all[idx] if terms is None else torch.softmax(local_logits(zb, z2b, terms), 1)
            st.batches.append(Batch.of(zb, z2b, r))

    def _seed_components(self, z: Tensor, perm: Tensor) -> Tensor:
        """The first components (an empty frozen memo for them), one-hot responsibilities."""
        n = z.shape[0]
        k0 = min(self.init_components, self.max_components, n)
        if k0 > 1:
            centers = kmeans_pp(z[perm[: min(n, 20000)]], k0, self._gen)
            lab = sq_distances(z, centers).argmin(1)
            k0 = centers.shape[0]
        else:
            lab = torch.zeros(n, dtype=torch.int64, device=self.device)
        r_all = torch.zeros(n, k0, dtype=torch.float64, device=self.device)
        r_all.scatter_(1, lab[:, None], 1.0)
        st = self._fit
        st.ids = st.new_ids(k0)
        st.frozen = Stats.zeros(k0, self._fmap.out_dim, self.device, with_c=True,
                                with_f=self.refit_features)
        st.task = None
        return r_all

    def _run(self, z: Tensor, z2: Tensor, n_laps: int, warm: list[Stats], fresh: bool = False,
             ) -> Stats:
        """Laps of memoVB over ``z`` (the active memo) with moves; returns its statistics."""
        st, rules = self._fit, self._rules()
        self._init_batches(z, z2, warm, fresh)
        fail: dict[int, float] = {}
        last = None
        try:
            for lap in range(n_laps):
                if lap > 0:
                    self._pass()
                self._lap += 1
                accepted, pending = self._moves(rules, fail) if lap < n_laps - 2 else (0, False)
                st.sort(self.gamma0)
                cur = rules.elbo(st.total())
                self._trace.append((self._lap, cur))
                if (
                    last is not None and accepted == 0 and not pending
                    and abs(cur - last) <= self.tol * abs(cur)
                ):
                    break
                last = cur
            full = self.refit_features
            out = Stats.zeros(self.n_components, self._fmap.out_dim, self.device, with_c=True,
                              with_f=full)
            for b in st.batches:
                out = out + Stats.from_resp(b.z, b.z2, b.r, with_c=True, with_f=full)
            return out
        finally:
            st.batches = []

    def _moves(self, rules: MoveRules, fail: dict[int, float]) -> tuple[int, bool]:
        """One lap's births, merges and deletes, recorded; returns how many were accepted and
        whether birth candidates were left untried."""
        done, pending = births(self._fit, rules, fail) if self.births else ([], False)
        if self.merges:
            done += merges(self._fit, rules)
        if self.deletes:
            done += deletes(self._fit, rules)
        self._history += [Move(a.kind, self._lap, self._task_index, a.gain, a.elbo, tuple(a.ids))
                          for a in done]
        return len(done), pending

    # ------------------------------------------------------------------ public fitting API
    def fit(self, x, n_laps: int = 50) -> DPMM:
        """Fit on ``x [n, dim]``, the whole data of the current task.

        Keeps the frozen memo (past tasks, streamed batches) and every component; rebuilds the
        current task's memo from ``x``. Calling ``fit`` again on the same ``x`` continues.
        Stops early once a lap accepts no move and the ELBO changes by less than ``tol``.
        """
        x = self._rows(x, allow_empty=False)
        if int(n_laps) < 1:
            raise ValueError(f"n_laps must be >= 1, got {n_laps}")
        self._setup(x)
        self._maybe_refit_features(x)
        z, z2 = self._z(x)
        st = self._fit
        warm = st.memos()
        task_before = st.task
        # the first fit of a task after end_task: the task starts in a component of its own
        fresh = self.fresh_task and task_before is None and self.is_fitted
        st.task = None
        try:
            st.task = self._run(z, z2, int(n_laps), warm, fresh)
        except BaseException:
            st.task = task_before
            raise
        return self

    def partial_fit(self, batch, n_laps: int = 5) -> DPMM:
        """Stream one batch: fit it for ``n_laps`` laps, then freeze its statistics.

        Births are judged on the batch; the batch's data is not kept. An empty batch is a no-op.
        """
        x = self._rows(batch, name="batch")
        if x.shape[0] == 0:
            return self
        self._setup(x)
        z, z2 = self._z(x)
        st = self._fit
        stats = self._run(z, z2, max(1, int(n_laps)), st.memos())
        st.frozen = st.frozen + stats
        return self

    def restart(self) -> DPMM:
        """Drop the fit so far (feature map, prior, components) before any task has ended.

        The next :meth:`fit` sets everything up from its own data, as the first fit did; ids
        continue after the ones given so far (a restarted component is a new component) and
        the random stream goes on. For data whose distribution moves while the first task
        trains (fused features of a network being trained): the map and the prior then come
        from the last data rather than the first.

        Raises:
            RuntimeError: a task has ended (its frozen statistics live in the current map).
        """
        if self._task_index > 0:
            raise RuntimeError(
                f"DPMM.restart after {self._task_index} finished task(s) would drop their frozen "
                "statistics; restart only within the first task"
            )
        self._fmap = None
        self._prior = None
        self._fit = FitState(next_id=self._fit.next_id)
        return self

    def end_task(self) -> DPMM:
        """Fold the current task's memo into the frozen past memo (no data is kept)."""
        st = self._fit
        if st.task is not None:
            st.frozen = st.task if st.frozen is None else st.frozen + st.task
            st.task = None
        self._task_index += 1
        return self

    # ------------------------------------------------------------------ inference
    def _posterior(self) -> Posterior:
        self._require_fitted()
        return global_step(self._fit.total(), self._prior, self.gamma0)

    def _logits(self, x) -> Tensor:
        self._require_fitted()
        x = self._rows(x)
        z, z2 = self._z(x)
        return local_logits(z, z2, local_terms(self._posterior()))

    def predict_proba(self, x) -> Tensor:
        """Responsibilities ``[n, K]`` (columns in the order of :meth:`components`)."""
        return torch.softmax(self._logits(x), 1)

    def predict(self, x) -> Tensor:
        """Stable component id of the most responsible component, ``int64 [n]``."""
        ids = self.ids.to(self.device)
        return ids[self._logits(x).argmax(1)]

    def score_samples(self, x) -> Tensor:
        """Log density of the posterior predictive (Student-t mixture) at ``x``, ``[n]``.

        In input units unless a reducing projection is used (then in projected units).
        """
        self._require_fitted()
        x = self._rows(x)
        z, _ = self._z(x)
        post = self._posterior()
        k, d = post.mean.shape
        logw = torch.log(expected_pi(post.a, post.b))
        nu = post.nu[:, None]
        s2 = post.beta * (post.kappa[:, None] + 1) / (post.kappa[:, None] * nu)
        lg = torch.special.gammaln
        const = (lg(0.5 * (nu + 1)) - lg(0.5 * nu) - 0.5 * torch.log(nu * math.pi * s2)).sum(1)
        out = torch.empty(z.shape[0], dtype=torch.float64, device=self.device)
        rows = max(1, 2**24 // max(1, k * d))
        for i in range(0, z.shape[0], rows):
            zz = z[i: i + rows, None, :]
            q = torch.log1p((zz - post.mean) ** 2 / (nu * s2))
            lp = const - (0.5 * (nu + 1) * q).sum(2)
            out[i: i + rows] = torch.logsumexp(lp + logw, 1)
        if self._fmap.projection is None or self._fmap.out_dim == self.dim:
            out += self._fmap.log_det()  # a full rotation has unit Jacobian
        return out

    def sample(self, n: int) -> tuple[Tensor, Tensor]:
        """Draw ``n`` points (input space) and the ids of the components that generated them."""
        self._require_fitted()
        post = self._posterior()
        w = expected_pi(post.a, post.b)
        comp = torch.multinomial((w / w.sum()).cpu(), int(n), replacement=True, generator=self._gen)
        eps = torch.randn(int(n), post.mean.shape[1], generator=self._gen, dtype=torch.float64)
        comp, eps = comp.to(self.device), eps.to(self.device)
        z = post.mean[comp] + eps * torch.sqrt(post.beta[comp] / post.nu[comp, None])
        return self._fmap.inverse_mean(z), self.ids.to(self.device)[comp]

    def components(self) -> Components:
        """Ids, weights ``E[pi]``, means and diagonal variances (input space), soft counts."""
        post = self._posterior()
        return Components(
            self.ids.to(self.device), expected_pi(post.a, post.b), self._fmap.inverse_mean(post.mean),
            self._fmap.inverse_variance(post.beta / post.nu[:, None]), self._fit.total().N.clone(),
        )

    def elbo(self) -> float:
        """ELBO of the stored memos (frozen + current task)."""
        self._require_fitted()
        return float(elbo(self._fit.total(), self._prior, self.gamma0))

    # ------------------------------------------------------------------ persistence
    def _config(self) -> dict:
        pv = self.prior_variance
        return dict(
            dim=self.dim, gamma0=self.gamma0, kappa0=self.kappa0, nu0=self.nu0,
            prior_variance=pv.clone() if isinstance(pv, Tensor) else pv,
            prior_scale=self.prior_scale,
            max_components=self.max_components, init_components=self.init_components,
            births=self.births, merges=self.merges, deletes=self.deletes,
            merge_frozen=self.merge_frozen, birth_children=self.birth_children, births_per_lap=self.births_per_lap,
            min_birth_size=self.min_birth_size, projection_dim=self.projection_dim,
            decorrelate=self.decorrelate, axis_ties=self.axis_ties,
            standardize=self.standardize, refit_features=self.refit_features,
            batch_size=self.batch_size, tol=self.tol,
            device=str(self.device), seed=self.seed, split_valley=self.split_valley,
            fresh_task=self.fresh_task,
        )

    def state_dict(self) -> dict:
        """Everything needed to predict and to continue fitting identically (CPU tensors)."""
        return {
            "version": _STATE_VERSION,
            "config": self._config(),
            "feature_map": None if self._fmap is None else self._fmap.state(),
            "prior": None if self._prior is None else {
                "mean": self._prior.mean.cpu().clone(), "beta": self._prior.beta.cpu().clone(),
                "kappa": self._prior.kappa, "nu": self._prior.nu},
            "ids": list(self._fit.ids),
            "next_id": self._fit.next_id,
            "frozen": None if self._fit.frozen is None else self._fit.frozen.state(),
            "task": None if self._fit.task is None else self._fit.task.state(),
            "history": [m.as_dict() for m in self._history],
            "trace": [[float(a), float(b)] for a, b in self._trace],
            "lap": self._lap,
            "task_index": self._task_index,
            "map_task": self._map_task,
            "rng": self._gen.get_state().clone(),
        }

    def load_state_dict(self, state: dict) -> DPMM:
        """Restore a :meth:`state_dict` (config included) onto this model's device."""
        if not isinstance(state, dict) or state.get("version") != _STATE_VERSION:
            raise ValueError(
                f"not a DPMM state (expected a dict with version={_STATE_VERSION}, got "
                f"{type(state).__name__} version={getattr(state, 'get', lambda _k: None)('version')})")
        cfg = dict(state["config"])
        cfg.pop("device", None)
        if int(cfg["dim"]) != self.dim:
            raise ValueError(f"state has dim={cfg['dim']}, this model has dim={self.dim}")
        loaded = DPMM(**cfg, device=self.device)  # the constructor checks the config
        loaded._restore(state)
        vars(self).update(vars(loaded))  # all or nothing: a bad state leaves this model as it was
        return self

    def _restore(self, state: dict) -> None:
        """Every part of the fitted state from a :meth:`state_dict`, onto this model's device."""
        dev = self.device
        fm, p = state["feature_map"], state["prior"]
        self._fmap = None if fm is None else FeatureMap.from_state(fm, dev)
        self._prior = None if p is None else NormalGammaPrior(
            p["mean"].to(dev, torch.float64), float(p["kappa"]), float(p["nu"]),
            p["beta"].to(dev, torch.float64))
        self._fit = FitState(
            frozen=None if state["frozen"] is None else Stats.from_state(state["frozen"], dev),
            task=None if state["task"] is None else Stats.from_state(state["task"], dev),
            ids=[int(i) for i in state["ids"]], next_id=int(state["next_id"]))
        self._history = [Move.from_dict(m) for m in state["history"]]
        self._trace = [(int(a), float(b)) for a, b in state["trace"]]
        self._lap = int(state["lap"])
        self._task_index = int(state["task_index"])
        self._map_task = int(state.get("map_task", self._task_index))
        self._gen = torch.Generator()
        self._gen.set_state(state["rng"])

    def save(self, path: str | os.PathLike) -> Path:
        """Write the state to ``path`` atomically (temporary file in the same folder, rename)."""
        state = check_plain(self.state_dict())  # what load() (weights_only) reads back
        path = atomic_write(path, lambda f: torch.save(state, f))
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, device: str | torch.device | None = None) -> DPMM:
        """Load a model written by :meth:`save` (onto ``device``, default: the saved one)."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no DPMM state at {path}")
        try:
            state = load_tensors(path)  # weights_only: a crafted pickle runs no code
        except UnsafeFileError as e:
            raise ValueError(f"{e}: not a DPMM state file (save one with DPMM.save)") from None
        except UnreadableFileError as e:
            raise ValueError(f"{path} is not a readable DPMM state: {e}") from None
        if not isinstance(state, dict) or "config" not in state:
            raise ValueError(f"{path} is not a DPMM state file")
        dev = device if device is not None else state["config"].get("device", "cpu")
        model = cls(dim=int(state["config"]["dim"]), device=dev)
        return model.load_state_dict(state)

    def __repr__(self) -> str:
        return (f"DPMM(dim={self.dim}, n_components={self.n_components}, gamma0={self.gamma0}, "
                f"task_index={self._task_index})")
