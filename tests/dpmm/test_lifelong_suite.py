"""Issue 18: the lifelong DPMM keeps families on data it was not tuned on.

Every case is a real lifelong run with the default arguments (``max_components=64``, the
knowledge spaces' table): ``fit`` + ``end_task`` per task, no data carried between tasks,
scored on fresh points of every family seen (:func:`dell_rl.dpmm.synthetic.run_lifelong`).
It must keep >= 90 % of the families (>= 80 % of a family's points in components it owns),
reach ARI >= 0.6 and use no more than 3 components per family.

Tuning and held-out data (the defaults were chosen by ``benchmarks/dpmm_sweep.py``):

* tuned on: the generators ``issue18``, ``benchmark``, ``unequal``, ``features64`` and
  ``traj64`` at seeds 0 and 2 (``traj64`` joined the tuning set after it failed as a
  held-out case: its failure led to capping the prior at the data's variance);
* held out, never run while tuning: seed 5 of every generator, so new random families for
  ``unequal``, ``noisy``, ``varied``, ``features64``, ``traj64``, ``gauss64`` and new draws
  and task orders for the others; the generators ``precise``, ``noisy``, ``revisit``,
  ``varied`` and ``gauss64`` were never in the sweep at all.

The tests below run the tuning seed 0 and the held-out seed 5 of each generator; the one
held-out case that fails is marked (``HELD_OUT_FAILURES``), not tuned away.
"""

from __future__ import annotations

import pytest
import torch

from dell_rl.dpmm import DPMM, NormalGammaPrior
from dell_rl.dpmm.stats import Stats
from dell_rl.dpmm.synthetic import (
    LIFELONG_CASES,
    lifelong_case,
    manoeuvre_families,
    run_lifelong,
)
from dell_rl.dpmm.valley import child_groups, valley_ratio

TUNING_GENERATORS = ("issue18", "benchmark", "unequal", "features64", "traj64")
HELD_OUT_SEED = 5


def _check(r: dict) -> None:
    msg = f"{r['case']} seed {r['seed']}: {r}"
    assert r["kept"] >= 0.9 * r["families"], msg
    assert r["ari"] >= 0.6, msg
    assert r["k"] <= 3 * r["families"], msg


@pytest.mark.parametrize("name", TUNING_GENERATORS)
def test_tuning_case(name):
    case = lifelong_case(name, 0)
    _check(run_lifelong(case, DPMM(dim=case.dim, max_components=64)))


#: held-out cases that fail, as measured when the suite was first run (kept strict: a fix
#: turns them into an XPASS failure, so whoever fixes one removes it here)
HELD_OUT_FAILURES = {
    # kept 10/10 but ARI 0.56, K 30 (3 x 10): four fast, tightly curving kinematic families
    # (heading turns by several radians within 5 s) are cut into 5-6 pieces each; their
    # curled paths project with density valleys, so the valley test keeps the pieces apart
    "unequal": "measured ARI 0.56, K 30: curled kinematic families over-split",
}


@pytest.mark.parametrize("name", [
    pytest.param(n, marks=pytest.mark.xfail(strict=True, reason=HELD_OUT_FAILURES[n]))
    if n in HELD_OUT_FAILURES else n for n in sorted(LIFELONG_CASES)])
def test_held_out_case(name):
    case = lifelong_case(name, HELD_OUT_SEED)
    _check(run_lifelong(case, DPMM(dim=case.dim, max_components=64)))


class TestCollapse:
    """The collapse of the report: the refit moved the memo but left the prior behind."""

    # "precise" seed 0 starts with standing still + accelerating from rest: no lateral motion,
    # so task 1 standardises the y columns by the 0.05 m noise; from task 2 on they span
    # metres, and a prior left in task-1 units expects components ~50x too wide laterally
    OLD_MOVES = dict(split_valley=None, fresh_task=False, prior_scale=1.0)

    def test_prior_left_behind_collapses(self, monkeypatch):
        monkeypatch.setattr(NormalGammaPrior, "affine", lambda self, a, b: self)
        r = run_lifelong(lifelong_case("precise", 0), DPMM(dim=20, max_components=64,
                                                           **self.OLD_MOVES))
        assert r["kept"] <= 2 and r["k"] <= 2 and r["ari"] < 0.2, r  # measured: 1, 1, 0.00

    def test_prior_carried_keeps_families(self):
        r = run_lifelong(lifelong_case("precise", 0), DPMM(dim=20, max_components=64,
                                                           **self.OLD_MOVES))
        assert r["kept"] >= 9, r

    def test_prior_follows_a_scaling_refit_exactly(self):
        # without a rotation the carried prior is exact: a component's posterior in input
        # units is the same before and after the refit, whatever its size
        x1, _ = manoeuvre_families({"stand_still": 600, "accelerate_from_rest": 600}, seed=1)
        x2, _ = manoeuvre_families({"lane_change_left": 600, "arc_right": 600}, seed=2)
        m = DPMM(dim=20, decorrelate=False, refit_features=True).fit(x1).end_task()
        before, scale = m.components(), m._fmap.scale.clone()
        var_in = m._prior.beta / m._prior.nu * m._fmap.scale**2
        m._maybe_refit_features(m._rows(x2))
        after = m.components()
        assert float(m._fmap.scale[-1] / scale[-1]) > 10.0  # the last y column rescaled
        assert torch.allclose(m._prior.beta / m._prior.nu * m._fmap.scale**2, var_in, rtol=1e-9)
        assert torch.allclose(after.variances, before.variances, rtol=1e-8)
        assert torch.allclose(after.means, before.means, rtol=1e-8, atol=1e-8)


class TestValley:
    def test_one_family_cut_in_pieces_is_joined(self):
        g = torch.Generator().manual_seed(0)
        x = torch.randn(2000, 8, generator=g, dtype=torch.float64) * torch.linspace(0.2, 3, 8)
        s = torch.nn.functional.one_hot((x[:, -1] > 0).long() + (x[:, -1] > 2).long(), 3)
        groups = child_groups(x, torch.ones(2000, dtype=torch.float64), s.double(), 0.45)
        assert groups.tolist() == [0, 0, 0]

    def test_separated_families_stay_apart(self):
        g = torch.Generator().manual_seed(1)
        a = torch.randn(800, 8, generator=g, dtype=torch.float64)
        b = torch.randn(200, 8, generator=g, dtype=torch.float64) + 5.0  # 4:1 sizes
        x = torch.cat([a, b])
        s = torch.zeros(1000, 2, dtype=torch.float64)
        s[:800, 0], s[800:, 1] = 1.0, 1.0
        assert child_groups(x, torch.ones(1000, dtype=torch.float64), s, 0.45).tolist() == [0, 1]

    def test_frozen_past_counts(self):
        # a new family absorbed by an old component: only the past shows the gap
        g = torch.Generator().manual_seed(2)
        x = torch.randn(500, 4, generator=g, dtype=torch.float64) + 6.0
        s = torch.zeros(500, 2, dtype=torch.float64)
        s[:, 1] = 1.0
        s[:5, 0], s[:5, 1] = 1.0, 0.0  # child 0: the old component, a few of the new rows
        past = torch.randn(1000, 4, generator=g, dtype=torch.float64)
        fixed0 = Stats(torch.tensor(1000.0, dtype=torch.float64), past.sum(0), (past**2).sum(0),
                       torch.tensor(0.0, dtype=torch.float64))
        w = torch.ones(500, dtype=torch.float64)
        assert child_groups(x, w, s, 0.45, fixed0=fixed0, min_mass=0.0).tolist() == [0, 1]

    def test_ratio_is_scale_free(self):
        g = torch.Generator().manual_seed(3)
        p = torch.cat([torch.randn(400, generator=g), torch.randn(400, generator=g) + 4]).double()
        wi, wj = (p < 2).double(), (p >= 2).double()
        r1 = valley_ratio(p, wi, wj, 0.0, 4.0)
        r2 = valley_ratio(p * 1e3, wi, wj, 0.0, 4e3)
        assert r1 < 0.45 and r1 == pytest.approx(r2, rel=1e-6)


class TestFreshTask:
    def test_a_revisited_task_adds_no_components(self):
        # the task's own component hands its rows back to the old families and goes away
        case = lifelong_case("issue18", 0)
        m = DPMM(dim=20, max_components=64)
        for i in range(2):
            m.fit(case.task(i)[0]).end_task()
        k = m.n_components
        x, _ = manoeuvre_families({"cruise": 1500, "stand_still": 1500}, seed=77)
        m.fit(x)
        assert m.n_components == k

    def test_refits_within_a_task_continue(self):
        # only the first fit after end_task starts a component; later fits continue warm
        x, _ = lifelong_case("issue18", 0).task(1)
        m = DPMM(dim=20).fit(lifelong_case("issue18", 0).task(0)[0]).end_task().fit(x)
        ids = m.ids.tolist()
        m.fit(x)
        assert m.ids.tolist() == ids
