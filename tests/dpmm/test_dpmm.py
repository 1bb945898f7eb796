"""Tests of dell_rl.dpmm: API, ELBO, moves, bad input, persistence, lifelong, quality.

Sizes: the 20-d single-fit comparison runs on 8k points (the benchmark runs 20k) and the
2816-d test on 3k points (the benchmark runs 10k); every other test uses the issue's sizes.
"""

from __future__ import annotations

import math

import pytest
import torch
from crafted_files import WritesAFile
from sklearn.metrics import adjusted_rand_score

from dell_rl.dpmm import DPMM, Components, FeatureMap, Move, Stats
from dell_rl.dpmm.standardize import principal_axes
from dell_rl.dpmm.stats import entropy_correction
from dell_rl.dpmm.synthetic import (
    TASK_FAMILIES,
    family_survival,
    separated_clusters,
    trajectory_families,
)


def _blobs(n=900, d=2, k=3, seed=0, sep=6.0):
    g = torch.Generator().manual_seed(seed)
    y = torch.arange(n) % k
    return torch.randn(n, d, generator=g) + sep * y[:, None].float(), y


def _finite_state(model: DPMM) -> bool:
    def walk(v):
        if isinstance(v, torch.Tensor):
            return not v.is_floating_point() or bool(torch.isfinite(v).all())
        if isinstance(v, dict):
            return all(walk(u) for u in v.values())
        if isinstance(v, (list, tuple)):
            return all(walk(u) for u in v)
        if isinstance(v, float):
            return math.isfinite(v)
        return True

    return walk(model.state_dict())


def ari(a, b) -> float:
    return float(adjusted_rand_score(a.cpu().numpy(), b.cpu().numpy()))


class TestAPI:
    def test_defaults_find_blobs(self):
        x, y = _blobs()
        m = DPMM(dim=2).fit(x)
        assert m.n_components == 3
        assert ari(y, m.predict(x)) > 0.99

    def test_outputs(self):
        x, _ = _blobs()
        m = DPMM(dim=2, seed=1).fit(x)
        c = m.components()
        assert isinstance(c, Components)
        k = m.n_components
        assert c.ids.shape == (k,) and c.means.shape == (k, 2) and c.variances.shape == (k, 2)
        assert torch.allclose(c.weights.sum(), torch.tensor(1.0, dtype=torch.float64), atol=0.02)
        p = m.predict_proba(x[:10])
        assert p.shape == (10, k) and torch.allclose(p.sum(1), torch.ones(10, dtype=torch.float64))
        assert set(m.predict(x).tolist()) <= set(c.ids.tolist())
        s = m.score_samples(x[:10])
        assert s.shape == (10,) and bool(torch.isfinite(s).all())
        xs, ids = m.sample(50)
        assert xs.shape == (50, 2) and set(ids.tolist()) <= set(c.ids.tolist())
        assert isinstance(m.elbo(), float)
        # the means are in input units
        assert sorted(round(v) for v in c.means[:, 0].tolist()) == [0, 6, 12]

    def test_score_is_a_density(self):
        g = torch.Generator().manual_seed(0)
        x = torch.randn(2000, 1, generator=g) * 2.0 + 3.0
        m = DPMM(dim=1).fit(x)
        grid = torch.linspace(-15, 21, 4001)[:, None]
        mass = torch.exp(m.score_samples(grid)).sum() * (grid[1, 0] - grid[0, 0])
        assert abs(float(mass) - 1.0) < 0.02

    def test_not_fitted(self):
        with pytest.raises(RuntimeError, match="fit"):
            DPMM(dim=3).predict(torch.zeros(2, 3))

    def test_bad_arguments(self):
        with pytest.raises(ValueError, match="gamma0"):
            DPMM(dim=2, gamma0=0.0)
        with pytest.raises(ValueError, match="projection_dim"):
            DPMM(dim=2, projection_dim=5)
        with pytest.raises(ValueError, match="shape"):
            DPMM(dim=2).fit(torch.zeros(4, 3))

    def test_max_components(self):
        x, _ = _blobs(k=6, sep=8.0)
        assert DPMM(dim=2, max_components=3).fit(x).n_components <= 3

    def test_numpy_input_and_projection(self):
        x, y = separated_clusters(600, dim=64, k=4, seed=3)
        m = DPMM(dim=64, projection_dim=8).fit(x.numpy())
        assert ari(y, m.predict(x)) > 0.95
        assert m.components().means.shape == (m.n_components, 64)


class TestELBO:
    def test_monotone_without_moves(self):
        x, _ = trajectory_families(4000, seed=1)
        m = DPMM(dim=20, init_components=12, births=False, merges=False, deletes=False)
        m.fit(x, n_laps=25)
        tr = [e for _, e in m.elbo_trace]
        assert len(tr) >= 5 and m.history == []
        for a, b in zip(tr, tr[1:], strict=False):
            assert b >= a - 1e-9 * abs(a)

    def test_every_move_raises_elbo(self):
        x, _ = trajectory_families(6000, seed=2)
        m = DPMM(dim=20).fit(x)
        kinds = {h.kind for h in m.history}
        assert {"birth", "merge"} <= kinds
        for h in m.history:
            assert isinstance(h, Move) and h.gain > 0.0
        # gains are consistent with the recorded ELBO after each move
        for a, b in zip(m.history, m.history[1:], strict=False):
            if a.lap == b.lap:
                assert b.elbo == pytest.approx(a.elbo + b.gain, rel=1e-12, abs=1e-6)
        assert m.elbo() == pytest.approx(m.elbo_trace[-1][1], rel=1e-12)

    def test_elbo_is_exact_for_memo(self):
        # the memo's ELBO equals the ELBO recomputed from scratch with the final responsibilities
        x, _ = _blobs(600, k=3)
        m = DPMM(dim=2, merges=False, deletes=False, births=False, init_components=3)
        m.fit(x, n_laps=30)
        from dell_rl.dpmm.posterior import elbo as elbo_fn
        from dell_rl.dpmm.stats import Stats

        z = m._fmap.transform(m._rows(x))
        r = m.predict_proba(x)
        e = float(elbo_fn(Stats.from_resp(z, z * z, r), m._prior, m.gamma0))
        assert e == pytest.approx(m.elbo(), abs=1e-3)

    def test_entropy_correction_is_exact_for_pairs(self):
        g = torch.Generator().manual_seed(0)
        r = torch.softmax(torch.randn(50, 4, generator=g, dtype=torch.float64) * 2, 1)
        c = entropy_correction(r)
        f = lambda v: torch.special.xlogy(v, v).sum()  # noqa: E731
        exact = f(r[:, 0] + r[:, 2]) - f(r[:, 0]) - f(r[:, 2])
        assert float(c[0, 2]) == pytest.approx(float(exact), rel=1e-10)


class TestBadInput:
    @pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
    def test_nonfinite_rows(self, bad):
        x = torch.randn(20, 3)
        x[7, 1] = bad
        m = DPMM(dim=3)
        with pytest.raises(ValueError, match=r"NaN or infinite.*rows \[7\]"):
            m.fit(x)
        m.fit(torch.randn(20, 3))
        with pytest.raises(ValueError, match="NaN or infinite"):
            m.partial_fit(x)
        with pytest.raises(ValueError, match="NaN or infinite"):
            m.predict(x)

    def test_duplicates_constant_dims_scales(self):
        g = torch.Generator().manual_seed(0)
        x = torch.randn(400, 5, generator=g, dtype=torch.float64)
        x[:, 1] = 7.0  # constant dimension
        x[:, 2] *= 1e6  # huge scale
        x[:200] = x[0]  # 200 duplicates of one point
        m = DPMM(dim=5).fit(x)
        assert _finite_state(m) and m.n_components >= 1
        assert bool(torch.isfinite(m.score_samples(x)).all())

    def test_all_identical(self):
        m = DPMM(dim=4).fit(torch.ones(100, 4))
        assert m.n_components == 1 and _finite_state(m)

    def test_single_point_and_empty_batch(self):
        m = DPMM(dim=3).fit(torch.tensor([[1.0, 2.0, 3.0]]))
        assert m.n_components == 1 and _finite_state(m)
        m.partial_fit(torch.zeros(0, 3))
        assert _finite_state(m)
        with pytest.raises(ValueError, match="empty"):
            DPMM(dim=3).fit(torch.zeros(0, 3))
        m2 = DPMM(dim=3).partial_fit(torch.zeros(0, 3))
        assert not m2.is_fitted

    def test_far_out_of_range_later_task(self):
        x, _ = _blobs()
        m = DPMM(dim=2).fit(x).end_task()
        m.fit(x * 1e3 + 1e5)
        assert _finite_state(m)


class TestPersistence:
    def test_save_load_identical(self, tmp_path):
        x, _ = trajectory_families(3000, seed=4)
        m = DPMM(dim=20, seed=3).fit(x, n_laps=6)
        path = m.save(tmp_path / "sub" / "dpmm.pt")
        assert [p.name for p in path.parent.iterdir()] == ["dpmm.pt"]  # no temp file left
        m2 = DPMM.load(path)
        assert torch.equal(m.predict_proba(x), m2.predict_proba(x))
        assert torch.equal(m.ids, m2.ids) and m.history == m2.history
        # identical continued fitting (moves and random choices included)
        m.fit(x, n_laps=6)
        m2.fit(x, n_laps=6)
        assert torch.equal(m.ids, m2.ids)
        assert torch.equal(m.predict_proba(x), m2.predict_proba(x))
        assert m.elbo() == m2.elbo()

    def test_state_dict_round_trip(self):
        x, _ = _blobs()
        m = DPMM(dim=2).fit(x).end_task()
        m2 = DPMM(dim=2).load_state_dict(m.state_dict())
        assert torch.equal(m.predict(x), m2.predict(x)) and m2.task_index == 1

    def test_bad_files(self, tmp_path):
        with pytest.raises(FileNotFoundError):
            DPMM.load(tmp_path / "missing.pt")
        bad = tmp_path / "bad.pt"
        bad.write_bytes(b"not a checkpoint")
        with pytest.raises(ValueError, match="not a readable DPMM state"):
            DPMM.load(bad)
        with pytest.raises(ValueError, match="dim"):
            DPMM(dim=3).load_state_dict(DPMM(dim=2).fit(_blobs()[0]).state_dict())
        bad.write_bytes(b"")
        with pytest.raises(ValueError, match=r"bad\.pt is empty"):
            DPMM.load(bad)

    def test_a_crafted_state_file_runs_no_code(self, tmp_path):
        path, marker = tmp_path / "dpmm.pt", tmp_path / "pwned"
        state = DPMM(dim=2).fit(_blobs()[0]).state_dict()
        torch.save({**state, "rng": WritesAFile(marker)}, path)
        with pytest.raises(ValueError, match=r"\(posix\.system\); reading it could run code.*not a DPMM state"):
            DPMM.load(path)
        assert not marker.exists()


class TestStreaming:
    def test_partial_fit_finds_clusters(self):
        x, y = _blobs(3000, k=3)
        perm = torch.randperm(3000, generator=torch.Generator().manual_seed(0))
        x, y = x[perm], y[perm]
        m = DPMM(dim=2)
        for chunk in x.split(500):
            m.partial_fit(chunk)
        assert m.n_components == 3 and ari(y, m.predict(x)) > 0.99

    def test_ids_stable_across_refits(self):
        x, _ = _blobs()
        m = DPMM(dim=2).fit(x)
        before = dict(zip(m.ids.tolist(), m.components().means.tolist(), strict=True))
        m.fit(x)
        after = dict(zip(m.ids.tolist(), m.components().means.tolist(), strict=True))
        assert before.keys() == after.keys()
        for i in before:
            assert torch.allclose(torch.tensor(before[i]), torch.tensor(after[i]), atol=1e-2)


class TestLifelong:
    def test_five_tasks_families_survive(self):
        m, x, y = self._five_tasks()
        surv = family_survival(y, m.predict(x))
        assert len(surv) == 10
        assert sum(v >= 0.8 for v in surv.values()) >= 9, surv
        assert m.history and all(h.gain > 0.0 for h in m.history)
        assert m.n_components <= 30  # families are not shattered (2-3 per family at most)

    def test_lifelong_elbo_monotone_without_moves(self):
        # the feature map is refitted between tasks, never during a fit
        m = DPMM(dim=20, init_components=4, births=False, merges=False, deletes=False)
        for i, fams in enumerate(TASK_FAMILIES[:3]):
            x, _ = trajectory_families(2000, fams, seed=100 + i)
            n0 = len(m.elbo_trace)
            m.fit(x, n_laps=10).end_task()
            tr = [e for _, e in m.elbo_trace[n0:]]
            assert len(tr) >= 2
            for a, b in zip(tr, tr[1:], strict=False):
                assert b >= a - 1e-9 * abs(a)

    def test_five_tasks_ari(self):
        m, x, y = self._five_tasks()
        assert ari(y, m.predict(x)) >= 0.6

    _cache: dict = {}

    def _five_tasks(self):
        if "run" in self._cache:
            return self._cache["run"]
        m = DPMM(dim=20)
        xs, ys = [], []
        for i, fams in enumerate(TASK_FAMILIES):
            x, y = trajectory_families(4000, fams, seed=100 + i)
            m.fit(x)
            m.end_task()
            xs.append(x)
            ys.append(y)
            # only the model is carried: no data passes from one task to the next
        self._cache["run"] = (m, torch.cat(xs), torch.cat(ys))
        return self._cache["run"]

    def test_feature_refit_carries_memo_exactly(self):
        # a refit map plus the affine change of a memo == the memo recomputed in the new space
        g = torch.Generator().manual_seed(0)
        x1, _ = trajectory_families(500, TASK_FAMILIES[0], seed=1)
        x2, _ = trajectory_families(500, TASK_FAMILIES[1], seed=2)
        x1, x2 = x1.double(), x2.double()
        fm = FeatureMap.fit(x1, 20, g)
        z1, z2 = fm.transform(x1), fm.transform(x2)
        r = torch.softmax(torch.randn(500, 4, generator=g, dtype=torch.float64) * 3, 1)
        memo = Stats.from_resp(z1, z1 * z1, r, with_c=True, with_f=True)
        zs = torch.cat([z1, z2])
        new, a, b = fm.refit(1000.0, zs.sum(0), zs.T @ zs)
        moved = memo.affine(a, b)
        y = new.transform(x1)
        ref = Stats.from_resp(y, y * y, r, with_f=True)
        for u, v in ((moved.Sx, ref.Sx), (moved.Sxx, ref.Sxx), (moved.F, ref.F)):
            assert torch.allclose(u, v, rtol=1e-9, atol=1e-8)
        assert torch.equal(moved.H, memo.H) and torch.equal(moved.C, memo.C)
        # the new map standardises and decorrelates all the data seen
        ya = new.transform(torch.cat([x1, x2]))
        cov = torch.cov(ya.T, correction=0)
        assert torch.allclose(ya.mean(0), torch.zeros(20, dtype=torch.float64), atol=1e-9)
        assert float((cov - torch.diag(torch.diagonal(cov))).abs().max()) < 1e-9

    def test_feature_refit_keeps_past_components(self, tmp_path):
        x1, _ = trajectory_families(1000, TASK_FAMILIES[0], seed=5)
        x2, _ = trajectory_families(1000, TASK_FAMILIES[1], seed=6)
        m = DPMM(dim=20).fit(x1).end_task()
        assert m.refit_features
        before = m.components()
        m2 = DPMM.load(m.save(tmp_path / "m.pt"))
        m._maybe_refit_features(m._rows(x2))
        after = m.components()
        assert not torch.equal(m._fmap.scale, m2._fmap.scale)
        big = before.counts > 10
        assert torch.allclose(after.means[big], before.means[big], rtol=1e-4, atol=1e-3)
        assert torch.allclose(after.counts, before.counts)
        # the refit happens once per task, and save/load continues identically across it
        m.fit(x2)
        m2.fit(x2)
        assert torch.equal(m.predict_proba(x2), m2.predict_proba(x2))
        scale = m._fmap.scale.clone()
        m.fit(x2)
        assert torch.equal(m._fmap.scale, scale)

    def test_past_components_persist(self):
        x1, _ = _blobs(600, k=2)
        m = DPMM(dim=2).fit(x1).end_task()
        old = set(m.ids.tolist())
        x2 = torch.randn(600, 2) + torch.tensor([30.0, -30.0])
        m.fit(x2)
        assert old <= set(m.ids.tolist())
        assert m.n_components == 3


class TestQuality:
    def test_trajectories_single_fit_beats_sklearn(self):
        from sklearn.mixture import BayesianGaussianMixture

        x, y = trajectory_families(8000, seed=0)
        ours = ari(y, DPMM(dim=20).fit(x).predict(x))
        sk = BayesianGaussianMixture(
            n_components=50, weight_concentration_prior_type="dirichlet_process",
            covariance_type="diag", random_state=0, max_iter=100,
        ).fit(x.numpy())
        theirs = float(adjusted_rand_score(y.numpy(), sk.predict(x.numpy())))
        assert ours >= 0.69 and ours >= theirs, (ours, theirs)

    def test_high_dimensional_births(self):
        x, y = separated_clusters(3000, dim=2816, k=30, seed=0)
        m = DPMM(dim=2816).fit(x)
        assert ari(y, m.predict(x)) >= 0.95


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
class TestCUDA:
    def test_cuda_matches_cpu(self):
        x, _ = _blobs()
        a = DPMM(dim=2, device="cpu").fit(x)
        b = DPMM(dim=2, device="cuda").fit(x.cuda())
        assert a.n_components == b.n_components
        assert torch.allclose(a.predict_proba(x), b.predict_proba(x).cpu(), atol=1e-6)


def test_merge_frozen_off_keeps_a_finished_tasks_component_out_of_merges():
    """Task 2's data lies next to task 1's: by default task 2's component merges into the old
    one; with merge_frozen=False no merge takes it. (The old mean still moves: most new frames
    are assigned to it, 0.31 m against 0.36 m with the merge on these blobs.)"""
    def two_tasks(merge_frozen: bool) -> tuple[DPMM, float]:
        torch.manual_seed(0)
        d = DPMM(dim=2, merge_frozen=merge_frozen, seed=0)
        d.fit(torch.randn(400, 2) * 0.5, n_laps=10)
        d.end_task()
        old = d.components().means[0].clone()
        d.fit(torch.randn(400, 2) * 0.5 + torch.tensor([0.8, 0.0]), n_laps=10)
        comps = d.components()
        return d, float((comps.means[comps.ids.tolist().index(0)] - old).norm())

    merged, drift_merged = two_tasks(True)
    assert any(m.kind == "merge" for m in merged._history) and merged.n_components == 1
    kept, drift_kept = two_tasks(False)
    assert not any(m.kind == "merge" for m in kept._history) and kept.n_components == 2
    assert drift_kept < drift_merged
    assert DPMM(dim=2).load_state_dict(kept.state_dict()).merge_frozen is False


def test_a_merge_keeps_the_older_id_even_when_the_newer_component_is_larger():
    """A finished task's 100 points, then 1,500 beside them: the new task's component absorbs the
    old one in a merge, and the survivor carries the old id (0), so the anchor a finished task
    was trained on keeps its identity (probes measure its drift and its frames' shares by id)."""
    torch.manual_seed(0)
    d = DPMM(dim=2, seed=0)
    d.fit(torch.randn(100, 2) * 0.5, n_laps=10)
    d.end_task()
    d.fit(torch.randn(1500, 2) * 0.5 + torch.tensor([0.5, 0.0]), n_laps=10)
    assert [m.kind for m in d._history].count("merge") >= 1
    assert d.components().ids.tolist() == [0]


def test_restart_sets_the_map_up_again_from_the_next_fit_within_the_first_task():
    """Issue 21's deviation 1: data whose distribution moves during the first task (fused
    features of a network in training). A restarted DPMM standardises with the next fit's data
    and gives new ids; the continued one keeps the first fit's scaling; after ``end_task`` a
    restart would drop frozen statistics and is refused."""
    g = torch.Generator().manual_seed(0)
    first = torch.randn(300, 2, generator=g) * 0.1
    later = torch.cat([torch.randn(300, 2, generator=g) + torch.tensor([20.0, -5.0]) + 6 * i for i in range(3)])
    continued = DPMM(dim=2, seed=0).fit(first)
    restarted = DPMM(dim=2, seed=0).fit(first)
    ids_before = set(restarted.ids.tolist())
    continued.fit(later)
    restarted.restart()
    assert not restarted.is_fitted
    restarted.fit(later)
    assert torch.allclose(restarted._fmap.shift, later.double().mean(0))
    assert torch.allclose(continued._fmap.shift, first.double().mean(0))
    assert restarted.n_components == 3
    assert not ids_before & set(restarted.ids.tolist())
    assert min(restarted.ids.tolist()) > max(ids_before)
    again = DPMM(dim=2).load_state_dict(restarted.state_dict())
    assert torch.equal(again.predict(later), restarted.predict(later))
    restarted.end_task()
    with pytest.raises(RuntimeError, match="restart only within the first task"):
        restarted.restart()


def test_colinear_blobs_survive_the_decorrelating_rotation():
    """Three blobs 20 sigma apart along x. Standardised, x and y are uncorrelated with unit
    variance (eigenvalues 0.987 and 1.013, within one sampling error of each other), so any
    rotation is a principal-axes rotation of the lossless PCA (``decorrelate``, the default for
    ``dim <= 256``). The solver's own (``axis_ties=0``) turns the blobs into parallel diagonal
    stripes that no diagonal component fits, and the fit keeps one component (measured: K = 1
    at separations 6, 8, 12 and 20); tied axes turned toward the coordinate axes (the default)
    keep the three. Real route-frame waypoints meet the same degeneracy: EmgBrake's x and y
    blocks have principal eigenvalues 9.99 and 9.94 (``data/cpu``, 1500 frames)."""
    g = torch.Generator().manual_seed(0)
    x = torch.cat([torch.randn(300, 2, generator=g) + torch.tensor([20.0 * i, 0.0]) for i in range(3)])
    assert DPMM(dim=2, seed=0, decorrelate=False).fit(x).n_components == 3
    assert DPMM(dim=2, seed=0, axis_ties=0.0).fit(x).n_components == 1
    tied = DPMM(dim=2, seed=0).fit(x)
    assert tied.n_components == 3
    assert torch.allclose(tied._fmap.projection, torch.eye(2, dtype=torch.float64), atol=1e-12)


def test_tied_axes_turn_toward_the_coordinates_and_distinct_ones_stay():
    """:func:`principal_axes`: a tied pair inside a 3-d space comes out on its coordinates,
    an axis with its own eigenvalue keeps the solver's direction; ``axis_ties`` is checked."""
    c, s = 0.6, 0.8
    evecs = torch.tensor([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    tied = principal_axes(torch.tensor([1.01, 1.0, 0.2], dtype=torch.float64), evecs, n=1000)
    assert torch.allclose(tied, torch.eye(3, dtype=torch.float64), atol=1e-12)
    apart = principal_axes(torch.tensor([3.0, 1.0, 0.2], dtype=torch.float64), evecs, n=1000)
    assert torch.allclose(apart, evecs, atol=1e-12)
    with pytest.raises(ValueError, match="axis_ties must be a finite number >= 0"):
        DPMM(dim=2, axis_ties=-1.0)
