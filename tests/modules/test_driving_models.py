"""Key contracts of the full models, anchor growth, checkpoints, the closed-loop policy."""

import io

import numpy as np
import pytest
import torch
from random_obs import random_obs

from dell_rl.control import WaypointController
from dell_rl.data import keys
from dell_rl.modules import (
    BaselineModel,
    DeLLModel,
    DrivingPolicy,
    ModelConfig,
    expected_speed,
    make_model,
    outputs,
)

TINY = ModelConfig.from_size("tiny")
D, KF, KT = TINY.dim, TINY.feature_anchors_max, TINY.trajectory_anchors_max
H = keys.ObservationSpec().shapes()[keys.AUX_BEV_SEMANTIC]

COMMON = {
    keys.MODEL_FUSED: (11, D),
    keys.MODEL_WAYPOINTS: (10, 2),
    keys.MODEL_TARGET_SPEED_LOGITS: (keys.NUM_SPEED_CLASSES,),
    outputs.MODEL_TARGET_SPEED: (),
    outputs.MODEL_BEV_SEMANTIC_LOGITS: (len(keys.BEV_SEMANTIC_CLASSES), *H),
    outputs.MODEL_DET_HEATMAP: (1, *H),
    outputs.MODEL_DET_OFFSET: (2, *H),
    outputs.MODEL_DET_SIZE: (2, *H),
    outputs.MODEL_DET_YAW: (2, *H),
}
FFEM_KEYS = {outputs.MODEL_FFEM_GATE: (11, D), outputs.MODEL_FFEM_ATTENTION: (11, KF)}
TFEM_KEYS = {outputs.MODEL_TFEM_GATE: (10, D), outputs.MODEL_TFEM_ATTENTION: (10, KT)}
EVO_KEYS = {
    keys.MODEL_ANCHOR_LOGITS: (KT,),
    keys.MODEL_ANCHOR_OFFSETS: (KT, 20),
    outputs.MODEL_ANCHOR_PROBS: (KT,),
    outputs.MODEL_ANCHOR_MASK: (KT,),
    outputs.MODEL_TRAJECTORY_CANDIDATES: (KT, 20),
    outputs.MODEL_PLANNER_ATTENTION: (KT, 10),
}


def dell(seed=0, n_traj=5, n_feat=4, **overrides):
    torch.manual_seed(seed)
    model = DeLLModel(TINY.replace(**overrides))
    g = torch.Generator().manual_seed(seed)
    model.trajectory_space.set_anchors(torch.randn(n_traj, 10, 2, generator=g) * 5)
    model.feature_space.set_anchors(torch.randn(n_feat, 11, D, generator=g))
    return model


def _check(out, expected, batch):
    for key, shape in expected.items():
        assert out.get(key).shape == (*batch, *shape), key
        if out.get(key).dtype.is_floating_point and key != keys.MODEL_ANCHOR_LOGITS:
            assert torch.isfinite(out.get(key)).all(), key


@pytest.mark.parametrize(
    "switches, expected",
    [
        ({}, {**COMMON, **FFEM_KEYS, **TFEM_KEYS, **EVO_KEYS}),
        ({"ffem": False}, {**COMMON, **TFEM_KEYS, **EVO_KEYS}),
        ({"tfem": False}, {**COMMON, **FFEM_KEYS, **EVO_KEYS}),
        ({"evolutionary_decoder": False}, {**COMMON, **FFEM_KEYS, **TFEM_KEYS}),
        ({"ffem": False, "tfem": False, "evolutionary_decoder": False}, COMMON),
    ],
)
def test_dell_key_contract_and_ablations(switches, expected):
    model = dell(**switches)
    out = model(random_obs(3))
    _check(out, expected, (3,))
    assert set(model.out_keys) == set(expected)
    absent = set(FFEM_KEYS) | set(TFEM_KEYS) | set(EVO_KEYS)
    absent -= set(expected)
    assert not any(k in out.keys(include_nested=True) for k in absent)


def test_baseline_key_contract_and_no_knowledge_space():
    model = make_model(TINY.replace(architecture="baseline"))
    assert type(model) is BaselineModel and not hasattr(model, "trajectory_space")
    _check(model(random_obs(2)), COMMON, (2,))
    assert set(model.out_keys) == set(COMMON)


@pytest.mark.parametrize("batch", [(), (2, 3)])
def test_any_batch_shape(batch):
    out = dell()(random_obs(*batch))
    _check(out, {**COMMON, **EVO_KEYS}, batch)


@pytest.mark.parametrize("factory", [lambda: BaselineModel(TINY), dell], ids=["baseline", "dell"])
def test_the_stored_uint8_raster_drives_the_model_like_its_float_value(factory):
    model = factory().eval()
    td = random_obs(2)
    stored = td.clone()
    stored[keys.OBS_BEV] = (td[keys.OBS_BEV] * keys.BEV_SCALE).round().to(torch.uint8)
    td[keys.OBS_BEV] = stored[keys.OBS_BEV].float() / keys.BEV_SCALE
    with torch.no_grad():
        a, b = model(stored)[keys.MODEL_WAYPOINTS], model(td)[keys.MODEL_WAYPOINTS]
    torch.testing.assert_close(a, b)


def test_gates_and_attention_are_inspectable():
    out = dell()(random_obs(2))
    gate = out.get(outputs.MODEL_FFEM_GATE)
    assert ((gate > 0) & (gate < 1)).all()
    attn = out.get(outputs.MODEL_FFEM_ATTENTION)
    assert attn[..., 4:].abs().max() == 0 and attn[..., :4].sum() > 0  # 4 feature anchors
    probs = out.get(outputs.MODEL_ANCHOR_PROBS)
    torch.testing.assert_close(probs.sum(-1), torch.ones(2))
    assert out.get(outputs.MODEL_ANCHOR_MASK)[:, :5].all()
    torch.testing.assert_close(out.get(outputs.MODEL_TARGET_SPEED),
                               expected_speed(out.get(keys.MODEL_TARGET_SPEED_LOGITS)))


def test_compute_aux_off_skips_the_aux_heads():
    model = dell()
    model.compute_aux = False
    out = model(random_obs(2))
    assert outputs.MODEL_BEV_SEMANTIC_LOGITS not in out.keys(include_nested=True)
    assert out.get(keys.MODEL_WAYPOINTS).shape == (2, 10, 2)


def test_planning_is_eval_without_aux_and_leaves_an_eval_model_untouched(monkeypatch):
    model = dell()
    with model.planning():
        assert not model.training and not model.compute_aux
        assert not any(m.training for m in model.modules())
    assert model.training and model.compute_aux
    model.eval()
    walks = []
    monkeypatch.setattr(type(model), "train", lambda self, mode=True: walks.append(mode) or self)
    with model.planning():
        assert not model.compute_aux
    assert walks == [] and not model.training and model.compute_aux


def test_planning_gives_every_submodule_its_own_mode_back():
    """A later task's frozen backbone is in eval mode inside a training model: it stays so."""
    model = dell()
    model.train()
    for m in model.backbone_modules():
        m.eval()
    before = {name: m.training for name, m in model.named_modules()}
    with model.planning():
        assert not any(m.training for m in model.modules())
    assert {name: m.training for name, m in model.named_modules()} == before
    assert not model.backbone.training and model.speed_head.training


def test_driving_copy_drives_the_same_whatever_the_training_froze():
    """A frozen backbone (requires_grad off) and the same weights loaded fresh (all on) give one
    driving copy: nothing in it requires gradients, and its plan is the same to the bit."""
    frozen = dell()
    for p in frozen.backbone_parameters():
        p.requires_grad_(False)
    loaded = dell()
    loaded.load_state_dict(frozen.state_dict())
    td = random_obs(4)
    a, b = frozen.driving_copy(), loaded.driving_copy()
    assert not any(p.requires_grad for m in (a, b) for p in m.parameters())
    assert any(p.requires_grad for p in frozen.parameters())  # the model itself is left as it was
    with torch.no_grad():
        out_a, out_b = a(td.clone()), b(td.clone())
    assert torch.equal(out_a[keys.MODEL_WAYPOINTS], out_b[keys.MODEL_WAYPOINTS])
    assert torch.equal(out_a[outputs.MODEL_TARGET_SPEED], out_b[outputs.MODEL_TARGET_SPEED])


def test_wrong_observation_shape_is_named():
    td = random_obs(2)
    td.set(keys.OBS_EGO, torch.zeros(2, 5))
    with pytest.raises(ValueError, match="obs.*ego.*per-frame shape"):
        dell()(td)


def test_growing_anchors_leaves_parameters_and_optimizer_untouched():
    model = dell(n_traj=3, n_feat=2)
    params = list(model.parameters())
    n_params = sum(p.numel() for p in params)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    td = random_obs(2)
    loss = model(td.clone()).get(keys.MODEL_WAYPOINTS).square().mean()
    loss.backward()
    opt.step()
    opt.zero_grad()
    # grow K -> K + n in both spaces (buffers change in place)
    means_ptr = model.trajectory_space.means.data_ptr()
    model.trajectory_space.set_anchors(torch.randn(3 + 7, 20) * 5)
    model.feature_space.set_anchors(torch.randn(2 + 5, 11 * D))
    assert model.trajectory_space.means.data_ptr() == means_ptr
    assert list(model.parameters()) == params and sum(p.numel() for p in params) == n_params
    assert all(p is q for p, q in zip(opt.param_groups[0]["params"], params, strict=True))
    out = model(td.clone())
    assert torch.isfinite(out.get(keys.MODEL_ANCHOR_LOGITS)[:, :10]).all()
    assert out.get(keys.MODEL_ANCHOR_LOGITS)[:, 10:].isinf().all()
    out.get(keys.MODEL_WAYPOINTS).square().mean().backward()
    opt.step()  # the same optimizer keeps working


def test_checkpoint_with_another_anchor_count_restores_it():
    src = dell(seed=1, n_traj=9, n_feat=6)
    src.eval()
    buf = io.BytesIO()
    torch.save(src.state_dict(), buf)
    buf.seek(0)
    dst = dell(seed=2, n_traj=3, n_feat=1)
    dst.eval()
    dst.load_state_dict(torch.load(buf, weights_only=True))
    assert dst.trajectory_space.num_active == 9 and dst.feature_space.num_active == 6
    td = random_obs(2)
    torch.testing.assert_close(dst(td.clone()).get(keys.MODEL_WAYPOINTS),
                               src(td.clone()).get(keys.MODEL_WAYPOINTS))


def test_checkpoint_into_a_model_with_other_table_sizes():
    src = dell(n_traj=6)
    dst = DeLLModel(TINY.replace(trajectory_anchors_max=8, feature_anchors_max=4))
    dst.load_state_dict(src.state_dict())
    assert dst.trajectory_space.num_active == 6 and dst.trajectory_space.means.shape == (8, 20)


def test_backbone_and_head_parameter_groups_partition_the_model():
    model = dell()
    n = sum(p.numel() for p in model.parameters())
    assert sum(p.numel() for p in model.backbone_parameters()) + sum(
        p.numel() for p in model.head_parameters()) == n


@pytest.mark.parametrize("factory", [lambda: dell(), lambda: BaselineModel(TINY)])
def test_policy_drives_with_the_world_controller(factory):
    model = factory()
    model.train()
    policy = DrivingPolicy(model)
    td = random_obs()
    out = policy(td.clone())
    assert out[keys.ACTION].shape == (2,) and out[keys.ACTION].dtype == torch.float32
    ctrl = WaypointController()
    want = ctrl(out[keys.MODEL_WAYPOINTS].numpy(), target_speed=float(out[outputs.MODEL_TARGET_SPEED]),
                speed=float(td[keys.OBS_EGO][0]))
    np.testing.assert_allclose(out[keys.ACTION].numpy(), want, rtol=1e-5, atol=1e-6)
    assert model.training and model.compute_aux  # restored
    batch = policy(random_obs(4))
    assert batch[keys.ACTION].shape == (4, 2)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("factory", [lambda: dell(), lambda: BaselineModel(TINY)])
def test_a_policy_on_the_gpu_drives_cpu_observations_like_on_the_cpu(factory):
    model = factory()
    cpu = DrivingPolicy(model.driving_copy())
    gpu = DrivingPolicy(model.driving_copy()).to("cuda")
    td = random_obs(4)
    a, b = cpu(td.clone()), gpu(td.clone())
    assert b[keys.ACTION].device.type == "cpu" and b[keys.MODEL_WAYPOINTS].device.type == "cpu"
    torch.testing.assert_close(b[keys.MODEL_WAYPOINTS], a[keys.MODEL_WAYPOINTS], rtol=1e-3, atol=1e-3)
    torch.testing.assert_close(b[keys.ACTION], a[keys.ACTION], rtol=1e-3, atol=1e-3)


CPU_SHAPE = {"bev_stem_stride": 4, "fusion_scales": 1, "decoder_objects": True, "speed_head": "relative"}


@pytest.mark.parametrize("arch", ["baseline", "dell"])
def test_cpu_shape_options_keep_the_key_contract(arch):
    """The patchify stem, the single fusion scale, object tokens in the decoder memory and the
    relative speed head change the computation, not the outputs' shapes."""
    model = make_model(TINY.replace(architecture=arch, **CPU_SHAPE))
    if arch == "dell":
        model.trajectory_space.set_anchors(torch.randn(5, 10, 2) * 5)
    assert model.backbone.fuse1 is None and model.backbone.stem[0].stride == (4, 4)
    out = model(random_obs(3))
    _check(out, {**COMMON, keys.MODEL_TARGET_SPEED_LOGITS: (len(keys.SPEED_CHANGE_BINS),)}, (3,))


def test_decoder_objects_reads_the_objects():
    """With the object tokens in the decoder memory, moving one present object changes the
    plan through the decoder even when the BEV raster and the fusion are the same."""
    model = BaselineModel(TINY.replace(decoder_objects=True)).eval()
    td = random_obs(1)
    td[keys.OBS_OBJECTS][0, 0, 0] = 1.0
    moved = td.clone()
    moved[keys.OBS_OBJECTS][0, 0, 1] += 10.0
    with torch.no_grad():
        a, b = model(td)[keys.MODEL_FUSED], model(moved)[keys.MODEL_FUSED]
    assert not torch.allclose(a, b)
    absent = td.clone()
    absent[keys.OBS_OBJECTS][..., 0] = 0.0  # padding everywhere: still finite
    with torch.no_grad():
        assert torch.isfinite(model(absent)[keys.MODEL_FUSED]).all()


def test_relative_speed_head_is_the_ego_speed_plus_the_expected_change():
    model = BaselineModel(TINY.replace(speed_head="relative")).eval()
    td = random_obs(4)
    with torch.no_grad():
        out = model(td)
    logits = out[keys.MODEL_TARGET_SPEED_LOGITS]
    change = (logits.softmax(-1) * torch.from_numpy(keys.SPEED_CHANGE_BINS)).sum(-1)
    want = (td[keys.OBS_EGO][:, 0] + change).clamp(min=0.0)
    torch.testing.assert_close(out[outputs.MODEL_TARGET_SPEED], want)


def test_relative_speed_loss_trains_the_change_of_the_ego_speed():
    """A relative head's loss is the two-hot cross-entropy of ``target - ego speed`` over
    ``keys.SPEED_CHANGE_BINS``: its minimiser drives exactly the expert's target."""
    from dell_rl.objectives.aux import speed_loss

    bins = torch.from_numpy(keys.SPEED_CHANGE_BINS)
    ego, target = torch.tensor([10.0, 1.0]), torch.tensor([8.5, 0.0])
    logits = torch.zeros(2, len(bins), requires_grad=True)
    opt = torch.optim.Adam([logits], lr=0.1)
    for _ in range(500):
        opt.zero_grad()
        speed_loss(logits, target, bins, ego).backward()
        opt.step()
    head = BaselineModel(TINY.replace(speed_head="relative")).speed_head
    torch.testing.assert_close(head.decode(logits.detach(), ego), target, atol=0.05, rtol=0)


@pytest.mark.parametrize("arch", ["baseline", "dell"])
def test_hidden_ego_speed_leaves_the_network_blind_to_it(arch):
    """``ego_speed_input=False``: the plan does not change with ``obs/ego``'s speed (absolute
    head), and a relative head still adds the true speed when decoding."""
    torch.manual_seed(0)
    model = make_model(TINY.replace(architecture=arch, ego_speed_input=False)).eval()
    if arch == "dell":
        model.trajectory_space.set_anchors(torch.randn(5, 10, 2) * 5)
    td = random_obs(3)
    faster = td.clone()
    faster[keys.OBS_EGO][:, 0] += 7.0
    with torch.no_grad():
        a, b = model(td.clone()), model(faster)
    torch.testing.assert_close(a[keys.MODEL_WAYPOINTS], b[keys.MODEL_WAYPOINTS])
    torch.testing.assert_close(a[outputs.MODEL_TARGET_SPEED], b[outputs.MODEL_TARGET_SPEED])
    assert td[keys.OBS_EGO][:, 0].abs().sum() > 0  # the input itself is left untouched
    relative = BaselineModel(TINY.replace(speed_head="relative", ego_speed_input=False)).eval()
    with torch.no_grad():
        a, b = relative(td.clone()), relative(faster)
    torch.testing.assert_close(a[keys.MODEL_TARGET_SPEED_LOGITS], b[keys.MODEL_TARGET_SPEED_LOGITS])
    torch.testing.assert_close(b[outputs.MODEL_TARGET_SPEED],
                               relative.speed_head.decode(b[keys.MODEL_TARGET_SPEED_LOGITS], faster[keys.OBS_EGO][:, 0]))


@pytest.mark.parametrize("arch", ["baseline", "dell"])
def test_multi_path_head_executes_its_best_scored_path(arch):
    """``waypoint_modes=3``: the model writes three paths and their scores, and
    ``model/waypoints`` is the highest-scoring path; DeLL's evolutionary decoder plans without
    the head, so only its ``evolutionary_decoder=False`` ablation writes the paths."""
    cfg = TINY.replace(architecture=arch, waypoint_modes=3, evolutionary_decoder=arch == "baseline")
    model = make_model(cfg).eval()
    with torch.no_grad():
        out = model(random_obs(4))
    _check(out, {**COMMON, outputs.MODEL_WAYPOINT_MODES: (3, 10, 2), outputs.MODEL_WAYPOINT_MODE_LOGITS: (3,)}, (4,))
    best = out[outputs.MODEL_WAYPOINT_MODE_LOGITS].argmax(-1)
    torch.testing.assert_close(out[keys.MODEL_WAYPOINTS], out[outputs.MODEL_WAYPOINT_MODES][torch.arange(4), best])
    evo = DeLLModel(TINY.replace(waypoint_modes=3))
    assert outputs.MODEL_WAYPOINT_MODES not in evo.out_keys and evo.waypoint_head is None
    with pytest.raises(ValueError, match="waypoint_modes"):
        TINY.replace(waypoint_modes=0)


@pytest.mark.parametrize("arch", ["baseline", "dell"])
def test_route_frame_plans_relative_to_the_route(arch):
    """``model.route_frame``: the baseline's multi-path head adds its offsets to anchors that
    follow the route of each frame (written for the loss); DeLL's decoder adds the route path
    to every candidate of its (route-relative) trajectory anchors."""
    from dell_rl.modules.heads import route_anchors, route_points
    from dell_rl.modules.model import route_frame_base

    obs = random_obs(4)
    ego = obs[keys.OBS_EGO]
    model = make_model(TINY.replace(architecture=arch, waypoint_modes=3, route_frame=True)).eval()
    plain = make_model(TINY.replace(architecture=arch, waypoint_modes=3)).eval()
    plain.load_state_dict(model.state_dict())
    if arch == "dell":
        for m in (model, plain):
            m.trajectory_space.set_anchors(torch.randn(5, 10, 2, generator=torch.Generator().manual_seed(1)))
    with torch.no_grad():
        out, ref = model(obs.clone()), plain(obs.clone())
    if arch == "baseline":
        anchors = route_anchors(route_points(ego), 3)
        torch.testing.assert_close(out[outputs.MODEL_WAYPOINT_ANCHORS], anchors)
        offsets = out[outputs.MODEL_WAYPOINT_MODES] - anchors
        torch.testing.assert_close(offsets, ref[outputs.MODEL_WAYPOINT_MODES] - plain.waypoint_head.anchors)
    else:
        base = route_frame_base(ego)
        torch.testing.assert_close(out[outputs.MODEL_TRAJECTORY_CANDIDATES] - base.reshape(4, 1, 20),
                                   ref[outputs.MODEL_TRAJECTORY_CANDIDATES])
        torch.testing.assert_close(out[keys.MODEL_WAYPOINTS] - base, ref[keys.MODEL_WAYPOINTS])
