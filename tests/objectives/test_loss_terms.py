"""The loss terms on hand-made inputs."""

import math

import numpy as np
import pytest
import torch

from dell_rl.data import keys
from dell_rl.modules import bev_cell_of, expected_speed
from dell_rl.objectives import (
    anchor_trajectory_loss,
    centernet_targets,
    detection_loss,
    focal_heatmap_loss,
    semantic_loss,
    speed_loss,
)
from dell_rl.objectives.aux import speed_two_hot

SPEC = keys.ObservationSpec()


def test_speed_loss_accepts_b_and_b1_targets():
    logits = torch.randn(4, keys.NUM_SPEED_CLASSES)
    t = torch.tensor([0.0, 3.5, 29.0, 2.0])
    torch.testing.assert_close(speed_loss(logits, t), speed_loss(logits, t[:, None]))
    with pytest.raises(ValueError, match="shape"):
        speed_loss(logits, torch.zeros(4, 2))


def test_speed_loss_refuses_class_indices_and_negative_speeds():
    logits = torch.randn(3, keys.NUM_SPEED_CLASSES)
    with pytest.raises(ValueError, match="since key contract v3 it holds the expert's target speed in m/s"):
        speed_loss(logits, torch.tensor([0, 3, 9]))
    with pytest.raises(ValueError, match=">= 0 m/s"):
        speed_loss(logits, torch.tensor([1.0, -0.5, 3.0]))


def test_two_hot_weights_give_the_speed_back():
    speeds = torch.tensor([0.0, 0.4, 7.5, 12.0, 22.9, 30.0, 33.0])
    w = speed_two_hot(speeds)
    assert torch.allclose(w.sum(-1), torch.ones(len(speeds)))
    assert ((w > 0).sum(-1) <= 2).all()
    classes = torch.from_numpy(keys.TARGET_SPEED_CLASSES)
    torch.testing.assert_close(w @ classes, speeds.clamp(max=30.0))
    np.testing.assert_allclose(w.numpy(), keys.speed_two_hot(speeds.numpy()), atol=1e-6)


def test_speed_loss_is_minimal_where_the_expected_speed_is_the_target():
    """The two-hot cross-entropy is minimised by the two-hot distribution itself, whose
    probability-weighted speed (what the controller tracks) is the continuous label."""
    target = torch.tensor([4.2, 16.5])
    logits = torch.zeros(2, keys.NUM_SPEED_CLASSES, requires_grad=True)
    opt = torch.optim.Adam([logits], lr=0.1)
    for _ in range(500):
        opt.zero_grad()
        speed_loss(logits, target).backward()
        opt.step()
    torch.testing.assert_close(expected_speed(logits.detach()), target, atol=0.05, rtol=0)


def test_semantic_loss_checks_resolution():
    with pytest.raises(ValueError, match="ObservationSpec"):
        semantic_loss(torch.zeros(1, 6, 16, 16), torch.zeros(1, 32, 32, dtype=torch.long))


def test_centernet_targets_place_boxes_where_the_raster_draws_them():
    boxes = torch.zeros(1, 3, 7)
    boxes[0, 0] = torch.tensor([10.3, -2.2, 5.0, 2.0, 0.5, 3.0, 0.0])
    boxes[0, 1] = torch.tensor([200.0, 0.0, 5.0, 2.0, 0.0, 0.0, 0.0])  # off the grid
    mask = torch.tensor([[True, True, False]])
    t = centernet_targets(boxes, mask, SPEC, grid=32)
    row, col = bev_cell_of(torch.tensor(10.3), torch.tensor(-2.2), SPEC, grid=32)
    assert t["cell"][0, 0].tolist() == [math.floor(row), math.floor(col)]
    assert t["valid"].tolist() == [[True, False, False]]
    assert t["heatmap"][0, math.floor(row), math.floor(col)] == 1.0
    assert int(t["heatmap"].eq(1.0).sum()) == 1
    torch.testing.assert_close(t["yaw"][0, 0], torch.tensor([math.sin(0.5), math.cos(0.5)]))
    assert ((t["offset"][0, 0] >= 0) & (t["offset"][0, 0] < 1)).all()


def test_detection_loss_is_small_for_a_perfect_prediction():
    boxes = torch.zeros(2, 2, 7)
    boxes[:, 0] = torch.tensor([12.0, 3.0, 5.0, 2.0, 0.3, 1.0, 0.0])
    mask = torch.tensor([[True, False], [True, False]])
    t = centernet_targets(boxes, mask, SPEC, grid=32)
    good = torch.logit(t["heatmap"].clamp(1e-4, 1 - 1e-4)).unsqueeze(1)
    r, c = t["cell"][0, 0]

    def maps(v):
        m = torch.zeros(2, 2, 32, 32)
        m[:, :, r, c] = v
        return m

    perfect = detection_loss(good, maps(t["offset"][0, 0]), maps(t["size"][0, 0]), maps(t["yaw"][0, 0]), t)
    bad = detection_loss(-good, maps(0.0), maps(0.0), maps(0.0), t)
    for k in ("offset", "size", "yaw"):
        assert perfect[k] < 1e-6 < bad[k]
    assert perfect["heatmap"] < 0.05 < bad["heatmap"]


def test_focal_loss_with_no_boxes_is_finite():
    loss = focal_heatmap_loss(torch.zeros(2, 8, 8), torch.zeros(2, 8, 8), torch.tensor(0.0))
    assert torch.isfinite(loss)


def test_anchor_loss_terms():
    target = torch.zeros(1, 10, 2)
    cands = torch.stack([torch.full((20,), 0.5), torch.full((20,), 3.0), torch.full((20,), 9.0)])[None]
    mask = torch.tensor([[True, True, False]])
    tau = 2.0
    dist = torch.tensor([0.5 * math.sqrt(20), 3.0 * math.sqrt(20)])
    y = torch.softmax(-dist / tau, 0)
    # logits that reproduce Y exactly give zero KL
    logits = torch.tensor([[*(torch.log(y) * tau).tolist(), float("-inf")]])
    terms = anchor_trajectory_loss(cands, logits, mask, target, temperature=tau)
    assert abs(float(terms["prob"])) < 1e-5
    assert float(terms["best"]) == pytest.approx(0.5 * 0.5**2)  # smooth L1 of 0.5 (beta 1)
    want_weighted = float(y[0]) * 0.125 + float(y[1]) * 2.5
    assert float(terms["weighted"]) == pytest.approx(want_weighted, rel=1e-5)
    # inactive rows take no part, whatever they hold
    cands2 = cands.clone()
    cands2[0, 2] = -1e4
    for k, v in anchor_trajectory_loss(cands2, logits, mask, target, tau).items():
        torch.testing.assert_close(v, terms[k])


def test_anchor_loss_gradients_are_finite_with_masked_rows():
    cands = torch.randn(3, 5, 20, requires_grad=True)
    logits = torch.randn(3, 5, requires_grad=True)
    mask = torch.tensor([True, True, False, True, False])
    masked_logits = logits.masked_fill(~mask, float("-inf"))
    terms = anchor_trajectory_loss(cands, masked_logits, mask, torch.randn(3, 10, 2))
    sum(terms.values()).backward()
    assert torch.isfinite(cands.grad).all() and torch.isfinite(logits.grad).all()
    assert logits.grad[:, ~mask].abs().max() == 0


def test_multi_path_loss_trains_the_path_of_the_nearest_anchor_and_scores_it():
    from dell_rl.modules.heads import lane_anchors
    from dell_rl.objectives import multi_path_loss

    anchors = lane_anchors(3)  # stay, one lane left, one lane right
    target = anchors[[0, 2]].clone()
    target[1, :, 1] *= 1.1  # the second frame changes lane to the right, a bit wider
    paths = anchors.expand(2, -1, -1, -1).clone().requires_grad_(True)
    logits = torch.zeros(2, 3, requires_grad=True)
    terms = multi_path_loss(paths, logits, target, anchors)
    want = (anchors[2, :, 1] * 0.1).abs().sum() / 20 / 2
    assert float(terms["best"].detach()) == pytest.approx(float(want), rel=1e-5)
    (terms["best"] + terms["select"]).backward()
    # frame 0 is assigned "stay", frame 1 "right": no waypoint gradient reaches the others
    assert paths.grad[0, 1:].abs().sum() == 0 and paths.grad[1, :2].abs().sum() == 0
    assert paths.grad[1, 2].abs().sum() > 0
    assert logits.grad[0, 0] < 0 < logits.grad[0, 1] and logits.grad[1, 2] < 0 < logits.grad[1, 0]


def test_multi_path_loss_assigns_each_frame_by_its_own_route_frame_anchors():
    """Per-frame anchors ``[B, M, 10, 2]`` (``model.route_frame``): a frame turning left along
    its route is "stay" for its own anchors, though its path lies nearest the fixed "left" one."""
    from dell_rl.modules.heads import route_anchors
    from dell_rl.objectives import multi_path_loss

    arcs = torch.as_tensor(keys.ROUTE_ARCS, dtype=torch.float32)
    heading = arcs / 15.0  # a left turn of radius 15 m
    step = torch.stack([torch.cos(heading), torch.sin(heading)], -1) * keys.WAYPOINT_SPACING
    turn = torch.cat([torch.zeros(1, 2), step[:-1].cumsum(0)])
    anchors = route_anchors(turn[None], 3)
    target = anchors[:, 0].clone()
    logits = torch.zeros(1, 3, requires_grad=True)
    terms = multi_path_loss(anchors.clone(), logits, target, anchors)
    terms["select"].backward()
    assert float(terms["best"]) == 0.0 and logits.grad[0, 0] < 0


def test_a_rare_lane_change_survives_in_a_multi_path_head_and_not_in_one_path():
    """The same input labelled "stay" on 70 % of frames and "change lane" (3.5 m left) on 30 %:
    one L1-regressed path sits at the median (stays), a multi-path head keeps both plans and
    scores the change at its share."""
    from dell_rl.modules import WaypointHead
    from dell_rl.objectives import multi_path_loss

    torch.manual_seed(0)
    n = 200
    target = torch.zeros(n, 10, 2)
    target[:, :, 0] = torch.arange(2.0, 21.0, 2.0)
    target[: int(0.3 * n), :, 1] = 3.5
    tokens = torch.randn(1, 10, 16).expand(n, -1, -1)
    heads = {m: WaypointHead(16, modes=m) for m in (1, 3)}
    for m, head in heads.items():
        opt = torch.optim.Adam(head.parameters(), lr=3e-3)
        for _ in range(600):
            opt.zero_grad()
            if m == 1:
                loss = (head(tokens) - target).abs().mean()
            else:
                paths, logits = head.paths(tokens)
                loss = sum(multi_path_loss(paths, logits, target, head.anchors).values())
            loss.backward()
            opt.step()
    with torch.no_grad():
        single = heads[1](tokens[:1])[0, -1, 1]
        paths, logits = heads[3].paths(tokens[:1])
    assert abs(float(single)) < 0.5  # the median: the lane change is gone
    assert float(paths[0, 0, -1, 1]) == pytest.approx(0.0, abs=0.3)
    assert float(paths[0, 1, -1, 1]) == pytest.approx(3.5, abs=0.3)
    probs = logits.softmax(-1)[0]
    assert float(probs[1]) == pytest.approx(0.3, abs=0.05) and float(probs[2]) < 0.05


def test_weighted_speed_loss_is_the_weighted_mean_and_ones_change_nothing():
    logits = torch.randn(4, keys.NUM_SPEED_CLASSES)
    target = torch.tensor([0.0, 3.5, 12.0, 2.0])
    torch.testing.assert_close(speed_loss(logits, target, weight=torch.ones(4)), speed_loss(logits, target))
    each = torch.stack([speed_loss(logits[i:i + 1], target[i:i + 1]) for i in range(4)])
    w = torch.tensor([5.0, 1.0, 1.0, 1.0])
    torch.testing.assert_close(speed_loss(logits, target, weight=w), (w * each).sum() / w.sum())


def test_speed_change_weights_mark_the_braking_and_the_start_frames():
    from dell_rl.objectives.driving import BRAKE_LABEL_MS, START_LABEL_MS, speed_change_weights

    ego = torch.tensor([8.0, 8.0, 8.0, 0.0, 0.0, 0.0, 2.0])
    target = torch.tensor([8.0 - BRAKE_LABEL_MS - 0.1, 8.0 - BRAKE_LABEL_MS + 0.1, 10.0, 0.0,
                           START_LABEL_MS, START_LABEL_MS - 0.1, 4.0])
    assert speed_change_weights(target[:, None], ego, 3.0).tolist() == [4.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    # standing and told to go: the start weight; rolling at 2 m/s and told to speed up: not a start
    assert speed_change_weights(target, ego, 3.0, 2.0).tolist() == [4.0, 1.0, 1.0, 1.0, 3.0, 1.0, 1.0]


def test_spread_target_temperature_softens_the_kl_target():
    """Candidates 3, 6 and 9 m from the expert: with τ = 1 m the target is nearly one-hot on
    the closest (KL against uniform logits ≈ log 3); scaled by the spread (2.45 m) it is softer."""
    target = torch.zeros(1, 10, 2)
    cands = torch.zeros(1, 3, 20)
    for i, d in enumerate((3.0, 6.0, 9.0)):
        cands[0, i, 0] = d  # one coordinate off by d: L2 distance d
    logits, mask = torch.zeros(1, 3), torch.ones(3, dtype=torch.bool)
    fixed = anchor_trajectory_loss(cands, logits, mask, target, 1.0)["prob"]
    spread = anchor_trajectory_loss(cands, logits, mask, target, 1.0, target_temperature="spread")["prob"]
    assert float(fixed) == pytest.approx(math.log(3) - 0.16, abs=0.05)
    assert float(spread) < 0.5 * float(fixed)
    with pytest.raises(ValueError, match="target_temperature"):
        anchor_trajectory_loss(cands, logits, mask, target, 1.0, target_temperature="adaptive")
