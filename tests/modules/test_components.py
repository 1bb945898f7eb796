"""Shapes and contracts of the building blocks: backbone, aux heads, scene decoder, FFEM/TFEM,
the evolutionary decoder."""

import pytest
import torch

from dell_rl.data import keys
from dell_rl.modules import (
    FFEM,
    TFEM,
    AuxiliaryHeads,
    DeLLModel,
    EvolutionaryTrajectoryDecoder,
    ModelConfig,
    PerceptionBackbone,
    SceneDecoder,
    bev_cell_of,
)

CFG = ModelConfig.from_size("tiny")


def test_backbone_aux_and_decoder_shapes(obs):
    td = obs(3)
    net = PerceptionBackbone(CFG)
    out = net(td[keys.OBS_BEV], td[keys.OBS_OBJECTS])
    assert out.bev_map.shape == (3, CFG.dim, 8, 8)
    assert out.fusion_attention.shape == (3, 64, 1 + 16)
    aux = AuxiliaryHeads(CFG)(out.bev_map, out.stage_maps)
    h = keys.ObservationSpec().shapes()[keys.AUX_BEV_SEMANTIC]
    assert aux["bev_semantic_logits"].shape == (3, len(keys.BEV_SEMANTIC_CLASSES), *h)
    for name in ("det_offset", "det_size", "det_yaw"):
        assert aux[name].shape == (3, 2, *h)
    assert aux["det_heatmap"].shape == (3, 1, *h)
    fused = SceneDecoder(CFG)(out.bev_map, td[keys.OBS_EGO])
    assert fused.shape == (3, 11, CFG.dim)


def test_backbone_reads_the_uint8_raster_as_its_float_value():
    torch.manual_seed(0)
    net = PerceptionBackbone(CFG).eval()
    raster = torch.randint(0, keys.BEV_SCALE + 1, (2, len(keys.BEV_CHANNELS), 64, 64), dtype=torch.uint8)
    objects = torch.zeros(2, 16, len(keys.OBJECT_FEATURES))
    with torch.no_grad():
        stored = net(raster, objects).bev_map
        scaled = net(raster.float() / keys.BEV_SCALE, objects).bev_map
    torch.testing.assert_close(stored, scaled)


def test_backbone_rejects_wrong_channels():
    with pytest.raises(ValueError, match="channels"):
        PerceptionBackbone(CFG)(torch.rand(1, 5, 64, 64), torch.zeros(1, 16, 10))


def test_empty_scene_is_finite():
    out = PerceptionBackbone(CFG)(torch.zeros(2, 7, 64, 64), torch.zeros(2, 16, 10))
    assert torch.isfinite(out.bev_map).all()


def test_bev_cell_matches_the_raster_convention():
    spec = keys.ObservationSpec()
    # ego (0, 0): 16 m behind the bottom edge of 64 m, centred laterally
    row, col = bev_cell_of(torch.tensor(0.0), torch.tensor(0.0), spec, grid=64)
    assert (float(row), float(col)) == (48.0, 32.0)
    row, col = bev_cell_of(torch.tensor(47.5), torch.tensor(31.5), spec, grid=64)
    assert (float(row), float(col)) == (0.5, 0.5)  # far front-left cell


@pytest.mark.parametrize("cls, n_tokens, anchor_dim", [(FFEM, 11, 11 * 32), (TFEM, 10, 20)])
def test_enhancement_masks_inactive_anchors(cls, n_tokens, anchor_dim):
    torch.manual_seed(0)
    mod = cls(dim=32, heads=2)
    x = torch.randn(4, n_tokens, 32)
    anchors = torch.randn(8, anchor_dim)
    mask = torch.tensor([True, True, True, False, False, False, False, False])
    out, gate, attn = mod(x, anchors, mask)
    assert out.shape == x.shape and gate.shape == x.shape and attn.shape == (4, n_tokens, 8)
    assert ((gate > 0) & (gate < 1)).all()
    assert attn[..., 3:].abs().max() == 0 and (attn.sum(-1) <= 1 + 1e-5).all()
    # content of inactive rows does not matter
    anchors2 = anchors.clone()
    anchors2[3:] = 1e3
    torch.testing.assert_close(mod(x, anchors2, mask)[0], out)
    # no active anchor at all: finite, and no attention to anchors
    out0, _, attn0 = mod(x, anchors, torch.zeros(8, dtype=torch.bool))
    assert torch.isfinite(out0).all() and attn0.abs().max() == 0


def test_tfem_identity_init_passes_the_tokens_through_and_still_learns():
    torch.manual_seed(0)
    x, anchors, mask = torch.randn(4, 10, 32), torch.randn(8, 20), torch.ones(8, dtype=torch.bool)
    assert not torch.allclose(TFEM(dim=32, heads=2)(x, anchors, mask)[0], x, atol=1e-3)
    mod = TFEM(dim=32, heads=2, identity_init=True)
    out, _, attn = mod(x, anchors, mask)
    torch.testing.assert_close(out, x)
    assert attn.sum(-1).min() > 0  # it reads the anchors; only its readout starts at zero
    out.square().sum().backward()
    assert mod.enhance.cross.out.weight.grad.abs().sum() > 0


def test_evolutionary_decoder_outputs_and_routing():
    torch.manual_seed(0)
    dec = EvolutionaryTrajectoryDecoder(32, 2, 1, temperature=0.5, top_k=1)
    anchors = torch.randn(6, 20) * 5
    mask = torch.tensor([True, False, True, True, False, True])
    out = dec(torch.randn(3, 10, 32), anchors, mask)
    assert out["logits"].shape == (3, 6) and out["offsets"].shape == (3, 6, 20)
    assert out["logits"][:, ~mask].isinf().all() and out["probs"][:, ~mask].eq(0).all()
    torch.testing.assert_close(out["probs"].sum(-1), torch.ones(3))
    # candidates = anchors + offsets on active rows
    torch.testing.assert_close(out["candidates"][:, mask], anchors[mask] + out["offsets"][:, mask])
    # top-1 routing executes the most probable candidate
    best = out["probs"].argmax(-1)
    torch.testing.assert_close(out["waypoints"].reshape(3, 20), out["candidates"][torch.arange(3), best])
    assert out["attention"].shape == (3, 6, 10)


def test_evolutionary_decoder_top_k_blends():
    torch.manual_seed(0)
    dec = EvolutionaryTrajectoryDecoder(32, 2, 1, top_k=3)
    anchors, mask = torch.randn(4, 20), torch.ones(4, dtype=torch.bool)
    out = dec(torch.randn(2, 10, 32), anchors, mask)
    p, i = out["probs"].topk(3, -1)
    want = (out["candidates"].gather(1, i[..., None].expand(-1, -1, 20)) * (p / p.sum(-1, keepdim=True))[..., None]).sum(1)
    torch.testing.assert_close(out["waypoints"].reshape(2, 20), want)


def test_evolutionary_decoder_without_anchors_says_what_to_do():
    dec = EvolutionaryTrajectoryDecoder(32, 2, 1)
    with pytest.raises(RuntimeError, match="refit"):
        dec(torch.randn(1, 10, 32), torch.zeros(4, 20), torch.zeros(4, dtype=torch.bool))


def test_new_anchor_adds_a_token_and_no_parameter():
    dec = EvolutionaryTrajectoryDecoder(32, 2, 1)
    n_params = sum(p.numel() for p in dec.parameters())
    anchors = torch.randn(8, 20)
    mask = torch.zeros(8, dtype=torch.bool)
    mask[:3] = True
    x = torch.randn(2, 10, 32)
    before = dec(x, anchors, mask)
    mask[3] = True
    after = dec(x, anchors, mask)
    assert sum(p.numel() for p in dec.parameters()) == n_params
    assert before["logits"][:, 3].isinf().all() and torch.isfinite(after["logits"][:, 3]).all()


def _ego(**values) -> torch.Tensor:
    ego = torch.zeros(len(keys.EGO_FEATURES))
    ego[keys.EGO_FEATURES.index("lead_gap")] = 100.0
    ego[keys.EGO_FEATURES.index("stop_dist")] = 100.0
    ego[keys.EGO_FEATURES.index("yield_dist")] = 100.0
    for name, v in values.items():
        ego[keys.EGO_FEATURES.index(name)] = v
    return ego


def _kinematics(ego: torch.Tensor) -> dict[str, float]:
    from dell_rl.modules.backbone import EGO_KINEMATIC_FEATURES, ego_kinematics

    return dict(zip(EGO_KINEMATIC_FEATURES, ego_kinematics(ego).tolist(), strict=True))


def test_ego_kinematics_give_the_deceleration_a_stop_needs():
    from dell_rl.modules.backbone import EGO_KINEMATIC_FEATURES, ego_kinematics

    brake = -keys.ACCELERATION_RANGE[0]
    k = _kinematics(_ego(speed=10.0, stop_dist=10.0))
    assert k["stop_decel"] == pytest.approx(5.0 / brake)  # 100 / (2 · 10) m/s²
    assert k["stop_near"] == pytest.approx(float(torch.tensor(-1.0).exp()))
    assert k["lead_decel"] == 0.0 and k["lead_near"] < 1e-4  # nobody ahead
    # a leader 20 m ahead, 6 m/s slower: 36 / 40 m/s² to match it; standing at the line: clipped
    k = _kinematics(_ego(speed=10.0, lead_gap=20.0, lead_speed=4.0, stop_dist=0.0))
    assert k["lead_decel"] == pytest.approx(0.9 / brake)
    assert k["stop_decel"] == 2.0 and k["stop_near"] == 1.0
    # 12 m/s, a give-way line 18 m ahead: 4 m/s² to stop there; no line: nothing
    k = _kinematics(_ego(speed=12.0, yield_dist=18.0))
    assert k["yield_decel"] == pytest.approx(4.0 / brake) and k["yield_near"] > 0.1
    assert _kinematics(_ego(speed=12.0, yield_dist=100.0))["yield_decel"] == 0.0
    # a follower 40 m behind in the left lane at the ego's 25 m/s: its IDM brakes
    # 2 · (33 / 40)² m/s² behind the ego; the same numbers with no lane there (the contract
    # writes gap 0) mean nothing; nobody on the right
    k = _kinematics(_ego(speed=25.0, left_lane=1.0, left_rear_gap=40.0, left_rear_speed=25.0))
    assert k["left_rear_brake"] == pytest.approx(2.0 * (33.0 / 40.0) ** 2 / brake) and k["right_rear_brake"] == 0.0
    assert _kinematics(_ego(speed=25.0, left_rear_gap=40.0, left_rear_speed=25.0))["left_rear_brake"] == 0.0
    # a faster follower brakes harder than a slower one; a standing or an oncoming one never
    faster, slower, standing, oncoming = (
        _kinematics(_ego(speed=20.0, right_lane=1.0, right_rear_gap=30.0, right_rear_speed=v))["right_rear_brake"]
        for v in (28.0, 18.0, 0.0, -20.0))
    assert faster > slower > 0.0 and standing == oncoming == 0.0
    # batched, and finite at speed 0 and distance 0
    batch = torch.stack([_ego(), _ego(stop_dist=0.0, lead_gap=0.0, yield_dist=0.0)])
    out = ego_kinematics(batch)
    assert out.shape == (2, len(EGO_KINEMATIC_FEATURES)) and torch.isfinite(out).all()


def test_scene_decoder_reads_the_kinematics_when_asked(obs):
    from dell_rl.modules.backbone import EGO_KINEMATIC_FEATURES

    td = obs(2)
    bev_map = torch.rand(2, CFG.dim, 8, 8)
    plain, kin = SceneDecoder(CFG), SceneDecoder(CFG.replace(ego_kinematics=True))
    assert kin.ego[0].in_features == plain.ego[0].in_features + len(EGO_KINEMATIC_FEATURES)
    assert kin(bev_map, td[keys.OBS_EGO]).shape == plain(bev_map, td[keys.OBS_EGO]).shape


def test_planner_without_anchor_attention_scores_each_anchor_on_its_own():
    """Paper eq. 5: adding an anchor leaves the logits and offsets of the old ones unchanged."""
    torch.manual_seed(0)
    dec = EvolutionaryTrajectoryDecoder(dim=32, heads=2, layers=2, anchor_attention=False).eval()
    with torch.no_grad():
        for p in dec.offset_head.parameters():  # zero-initialised: make the offsets depend on the token
            p.normal_(0.0, 0.1)
    anchors, traj = torch.randn(6, 20), torch.randn(3, 10, 32)
    four = dec(traj, anchors, torch.tensor([True] * 4 + [False] * 2))
    five = dec(traj, anchors, torch.tensor([True] * 5 + [False]))
    torch.testing.assert_close(four["logits"][:, :4], five["logits"][:, :4])
    torch.testing.assert_close(four["offsets"][:, :4], five["offsets"][:, :4])
    mixing = EvolutionaryTrajectoryDecoder(dim=32, heads=2, layers=2).eval()  # today's default
    a = mixing(traj, anchors, torch.tensor([True] * 4 + [False] * 2))["logits"][:, :4]
    b = mixing(traj, anchors, torch.tensor([True] * 5 + [False]))["logits"][:, :4]
    assert not torch.allclose(a, b)
    model = DeLLModel(CFG.replace(planner_anchor_attention=False))
    assert all(layer.self_attn is None for layer in model.trajectory_decoder.layers)


def test_speed_hold_stands_on_a_split_decision_and_needs_relative_bins():
    from dell_rl.modules import ModelConfig
    from dell_rl.modules.heads import HOLD_BELOW_MS, SpeedHead

    bins = torch.as_tensor(keys.SPEED_CHANGE_BINS)
    logits = torch.full((3, len(bins)), -1e9)
    stay, up = int((bins == 0.0).nonzero()), int((bins == 1.0).nonzero())
    logits[:, stay], logits[:, up] = torch.tensor(0.6).log(), torch.tensor(0.4).log()
    logits[2, stay], logits[2, up] = torch.tensor(0.4).log(), torch.tensor(0.6).log()  # sure enough to go
    ego = torch.tensor([0.0, HOLD_BELOW_MS + 0.5, 0.0])
    plain, held = SpeedHead(8, relative=True), SpeedHead(8, relative=True, hold=True)
    torch.testing.assert_close(plain.decode(logits, ego), ego + torch.tensor([0.4, 0.4, 0.6]))
    # standing and split 60/40: stand; rolling above the hold speed, or 60 % go: the average
    torch.testing.assert_close(held.decode(logits, ego), torch.tensor([0.0, ego[1] + 0.4, 0.6]))
    with pytest.raises(ValueError, match="speed_hold needs model.speed_head: relative"):
        ModelConfig(speed_hold=True)
    with pytest.raises(ValueError, match="relative bins"):
        SpeedHead(8, hold=True)
