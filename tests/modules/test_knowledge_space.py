import io

import pytest
import torch

from dell_rl.modules import FeatureKnowledgeSpace, TrajectoryKnowledgeSpace


def _families(n_per=60, seed=0):
    """Expert-like waypoints from three manoeuvre families (straight, left, right), [N, 10, 2]."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(1, 11) * 0.25
    out = []
    for lateral in (-4.0, 0.0, 4.0):
        v = 10 + torch.randn(n_per, 1, generator=g) * 0.3
        x = v * t
        y = lateral * (t / 2.5) ** 2 + torch.randn(n_per, 10, generator=g) * 0.05
        out.append(torch.stack([x, y.expand(n_per, 10)], -1))
    return torch.cat(out)


def test_set_anchors_keeps_rows_of_surviving_ids():
    space = TrajectoryKnowledgeSpace(max_anchors=6)
    space.set_anchors(torch.ones(3, 20) * torch.arange(3.0)[:, None], ids=torch.tensor([10, 11, 12]))
    row_of_11 = int((space.ids == 11).nonzero())
    space.set_anchors(torch.ones(3, 20) * 7, ids=torch.tensor([13, 11, 14]))
    assert int((space.ids == 11).nonzero()) == row_of_11
    assert sorted(space.active_ids().tolist()) == [11, 13, 14] and space.num_active == 3
    assert space.means[~space.active].abs().sum() == 0


def test_set_anchors_validates():
    space = TrajectoryKnowledgeSpace(max_anchors=2)
    with pytest.raises(ValueError, match="exceed the table"):
        space.set_anchors(torch.zeros(3, 20))
    with pytest.raises(ValueError, match="flatten"):
        space.set_anchors(torch.zeros(2, 7))
    with pytest.raises(ValueError, match="unique"):
        space.set_anchors(torch.zeros(2, 20), ids=torch.tensor([1, 1]))
    space.set_anchors(torch.zeros(0, 20))
    assert space.num_active == 0


def test_refit_with_the_real_dpmm_and_serialise():
    space = TrajectoryKnowledgeSpace(max_anchors=16, n_laps=20)
    k = space.refit(_families())
    # the table holds exactly the DPMM's components (clustering quality is tested in tests/dpmm)
    comps = space.dpmm.components()
    assert 1 <= k <= 16 and space.num_active == k == comps.ids.numel()
    a = space.anchors()
    order = torch.argsort(a["ids"])
    ref = torch.argsort(comps.ids)
    torch.testing.assert_close(a["means"][order], comps.means[ref].float())
    torch.testing.assert_close(a["variances"][order], comps.variances[ref].float())
    assert a["means"].shape == (k, 20) and torch.isfinite(a["variances"]).all()
    # state (anchors and DPMM) round-trips through torch.save
    buf = io.BytesIO()
    torch.save(space.state_dict(), buf)
    buf.seek(0)
    other = TrajectoryKnowledgeSpace(max_anchors=16)
    other.load_state_dict(torch.load(buf, weights_only=True))
    torch.testing.assert_close(other.means, space.means)
    assert other.dpmm is not None and other.dpmm.n_components == space.dpmm.n_components
    # continue: end the task, refit on new data keeps old ids
    old_ids = set(other.active_ids().tolist())
    other.end_task()
    other.refit(_families(seed=1) + torch.tensor([0.0, 8.0]))
    assert old_ids <= set(other.active_ids().tolist())


def test_feature_space_refit_on_fused_shapes():
    g = torch.Generator().manual_seed(0)
    centres = torch.randn(3, 11 * 8, generator=g) * 5
    x = (centres.repeat_interleave(50, 0) + torch.randn(150, 88, generator=g) * 0.1).view(150, 11, 8)
    space = FeatureKnowledgeSpace(88, max_anchors=8, dpmm_kwargs={"projection_dim": 8})
    assert space.refit(x) >= 2
    assert space.means.shape == (8, 88)


def test_load_into_a_table_of_another_size():
    big = TrajectoryKnowledgeSpace(max_anchors=10)
    big.set_anchors(torch.randn(4, 20), ids=torch.tensor([3, 5, 8, 9]))
    small = TrajectoryKnowledgeSpace(max_anchors=6)
    small.load_state_dict(big.state_dict())
    assert small.num_active == 4 and sorted(small.active_ids().tolist()) == [3, 5, 8, 9]
    torch.testing.assert_close(small.anchors()["means"], big.anchors()["means"])
    tiny = TrajectoryKnowledgeSpace(max_anchors=3)
    with pytest.raises(RuntimeError, match="anchors_max >= 4"):
        tiny.load_state_dict(big.state_dict())


def test_restart_first_task_refits_from_scratch_until_a_task_ends():
    """``restart_first_task`` (``model.dpmm_feature_restart_first_task``): every refit before
    the first ``end_task`` starts the DPMM afresh (new ids, the map of the latest data); from
    the second task on the space continues, so the first task's anchors persist."""
    waypoints = _families()
    shifted = waypoints + torch.tensor([0.0, 30.0])
    space = TrajectoryKnowledgeSpace(max_anchors=16, restart_first_task=True, seed=0)
    space.refit(waypoints)
    first_ids = set(space.active_ids().tolist())
    space.refit(shifted)
    assert not first_ids & set(space.active_ids().tolist())
    assert torch.allclose(space.dpmm._fmap.shift.float(), shifted.reshape(len(shifted), -1).mean(0), atol=1e-4)
    space.end_task()
    task1_ids = set(space.active_ids().tolist())
    space.refit(waypoints)
    assert task1_ids <= set(space.active_ids().tolist())
    assert "restart_first_task=True" in repr(space)


def test_the_model_config_switch_reaches_the_feature_space_only():
    from dell_rl.modules import DeLLModel, ModelConfig

    on = DeLLModel(ModelConfig.from_size("tiny", dpmm_feature_restart_first_task=True))
    off = DeLLModel(ModelConfig.from_size("tiny"))
    assert on.feature_space.restart_first_task and not on.trajectory_space.restart_first_task
    assert not off.feature_space.restart_first_task


def test_axis_ties_reach_both_spaces_dpmms():
    from dell_rl.modules import DeLLModel, ModelConfig

    model = DeLLModel(ModelConfig.from_size("tiny", dpmm_axis_ties=0.0))
    torch.manual_seed(0)
    for space, x in ((model.trajectory_space, torch.randn(200, 20)),
                     (model.feature_space, torch.randn(200, model.cfg.fused_dim))):
        space.refit(x, n_laps=2)
        assert space.dpmm.axis_ties == 0.0
    assert DeLLModel(ModelConfig.from_size("tiny")).trajectory_space.dpmm_kwargs["axis_ties"] == 1.0
    with pytest.raises(ValueError, match="model.dpmm_axis_ties must be a finite number >= 0"):
        ModelConfig.from_size("tiny", dpmm_axis_ties=-1.0)


def test_assign_names_each_point_by_its_dpmm_id():
    space = TrajectoryKnowledgeSpace(max_anchors=16, n_laps=20)
    with pytest.raises(RuntimeError, match="no DPMM yet: call refit"):
        space.assign(_families())
    straight = torch.randn(200, 10, 2, generator=torch.Generator().manual_seed(0)) * 0.05
    space.refit(straight)
    space.end_task()
    left = straight + torch.linspace(0, 9, 10)[:, None] * torch.tensor([0.0, 1.0])
    space.refit(left)
    x = torch.cat([straight, left])
    ids = space.assign(x)
    assert ids.dtype == torch.int64 and ids.shape == (len(x),)
    assert set(ids.tolist()) <= set(space.active_ids().tolist())
    assert torch.equal(ids, space.dpmm.predict(x.reshape(len(x), -1).double()))
    # standing still keeps the first task's component (id 0); the new family takes another
    assert set(ids[:200].tolist()) == {0} and 0 not in set(ids[200:].tolist())
