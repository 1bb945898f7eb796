"""The LossModules: output keys, key remapping, stage-1 mode, ablations, anchors seen live."""

import pytest
import torch
from synthetic_frames import make_frames

from dell_rl.data import keys
from dell_rl.modules import BaselineModel, DeLLModel, ModelConfig
from dell_rl.objectives import BaselineLoss, DeLLLoss, total_loss

TINY = ModelConfig.from_size("tiny")
FRAMES = make_frames(8, seed=3)


def dell_model(**overrides):
    torch.manual_seed(0)
    model = DeLLModel(TINY.replace(**overrides))
    model.trajectory_space.set_anchors(FRAMES[keys.EXPERT_WAYPOINTS][:4])
    return model


def test_dell_loss_terms_are_separate_and_sum_to_l():
    loss = DeLLLoss(dell_model())
    out = loss(FRAMES.clone())
    terms = {k for k in out.keys() if k.startswith("loss")}
    assert terms == {"loss_sem", "loss_det", "loss_traj", "loss_speed"}
    torch.testing.assert_close(
        out["loss_traj"], out["traj_prob"] + out["traj_best"] + out["traj_weighted"])
    torch.testing.assert_close(
        out["loss_det"], out["det_heatmap"] + out["det_offset"] + out["det_size"] + out["det_yaw"])
    for k in ("traj_prob", "det_heatmap", "ade", "speed_mae"):
        assert not out[k].requires_grad
    total = total_loss(out)
    total.backward()
    grads = [p.grad for p in loss.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


def test_baseline_loss_is_l1_on_waypoints():
    model = BaselineModel(TINY)
    loss = BaselineLoss(model)
    out = loss(FRAMES.clone())
    model.eval()
    loss.eval()
    out = loss(FRAMES.clone())
    pred = model(FRAMES.clone())[keys.MODEL_WAYPOINTS]
    torch.testing.assert_close(out["loss_traj"], (pred - FRAMES[keys.EXPERT_WAYPOINTS]).abs().mean())


def test_target_speed_with_a_trailing_dim():
    frames = FRAMES.clone()
    frames.set(keys.EXPERT_TARGET_SPEED, frames[keys.EXPERT_TARGET_SPEED][:, None])
    loss = BaselineLoss(BaselineModel(TINY))
    loss.eval()
    a, b = loss(frames)["loss_speed"], loss(FRAMES.clone())["loss_speed"]
    torch.testing.assert_close(a, b)


def test_set_keys_reads_renamed_labels():
    frames = FRAMES.clone()
    frames.set(("teacher", "wp"), frames.pop(keys.EXPERT_WAYPOINTS))
    loss = DeLLLoss(dell_model())
    with pytest.raises(KeyError):
        loss(frames.clone())
    loss.set_keys(waypoints=("teacher", "wp"))
    assert ("teacher", "wp") in loss.in_keys
    assert torch.isfinite(loss(frames)["loss_traj"])


def test_aux_only_stage_and_coefficients():
    loss = DeLLLoss(dell_model(), aux_only=True, det_coef=0.5)
    out = loss(FRAMES.clone())
    assert {k for k in out.keys() if k.startswith("loss")} == {"loss_sem", "loss_det"}
    sum_det = out["det_heatmap"] + out["det_offset"] + out["det_size"] + out["det_yaw"]
    torch.testing.assert_close(out["loss_det"], 0.5 * sum_det)


def test_ablation_without_evolutionary_decoder_uses_l1():
    out = DeLLLoss(dell_model(evolutionary_decoder=False))(FRAMES.clone())
    assert "traj_prob" not in out.keys() and torch.isfinite(out["loss_traj"])


def test_loss_sees_anchors_set_after_construction():
    model = dell_model()
    loss = DeLLLoss(model)
    loss.eval()
    before = loss(FRAMES.clone())["loss_traj"].detach()
    model.trajectory_space.set_anchors(FRAMES[keys.EXPERT_WAYPOINTS])  # the exact answers
    after = loss(FRAMES.clone())
    assert float(after["traj_best"]) < float(before) and after["traj_best"] < 0.5
    n_params = sum(p.numel() for p in loss.parameters())
    assert n_params == sum(p.numel() for p in model.parameters())


def test_wrong_model_types_are_refused():
    with pytest.raises(TypeError, match="BaselineLoss"):
        DeLLLoss(BaselineModel(TINY))
    with pytest.raises(TypeError, match="dell_rl.modules"):
        BaselineLoss(torch.nn.Linear(2, 2))


def test_multi_path_baseline_loss_trains_the_nearest_anchor():
    torch.manual_seed(0)
    model = BaselineModel(TINY.replace(waypoint_modes=3)).eval()
    loss = BaselineLoss(model).eval()
    out = loss(FRAMES.clone())
    torch.testing.assert_close(out["loss_traj"], out["traj_best"] + out["traj_select"])
    paths = model(FRAMES.clone())[("model", "waypoint_modes")]
    target = FRAMES[keys.EXPERT_WAYPOINTS]
    anchors = model.waypoint_head.anchors
    assigned = (anchors.unsqueeze(0) - target.unsqueeze(1)).abs().flatten(2).mean(-1).argmin(-1)
    chosen = paths[torch.arange(len(target)), assigned]
    torch.testing.assert_close(out["traj_best"], (chosen - target).abs().mean())
    total_loss(out).backward()


def test_brake_weight_reweights_only_the_speed_term():
    frames = FRAMES.clone()
    speed = frames[keys.OBS_EGO][:, keys.EGO_FEATURES.index("speed")]
    frames.set(keys.EXPERT_TARGET_SPEED, (speed - 3.0).clamp(min=0.0))  # every frame brakes...
    frames[keys.EXPERT_TARGET_SPEED][:4] = speed[:4]  # ...but the first four
    torch.manual_seed(0)
    model = BaselineModel(TINY).eval()
    plain, weighted = BaselineLoss(model), BaselineLoss(model, brake_weight=3.0)
    a, b = plain(frames.clone()), weighted(frames.clone())
    torch.testing.assert_close(a["loss_traj"], b["loss_traj"])
    assert not torch.allclose(a["loss_speed"], b["loss_speed"])
    with pytest.raises(ValueError, match="brake_weight"):
        BaselineLoss(model, brake_weight=-1.0)


def test_executed_plan_term_of_eq_9_when_asked():
    frames = FRAMES.clone()
    plain = DeLLLoss(dell_model())(frames.clone())
    assert "traj_executed" not in plain.keys()
    model = dell_model(executed_plan_loss=True).eval()
    out = DeLLLoss(model)(frames.clone())
    plan = model(FRAMES.clone())[keys.MODEL_WAYPOINTS]
    want = torch.nn.functional.smooth_l1_loss(plan.reshape(len(plan), -1),
                                              FRAMES[keys.EXPERT_WAYPOINTS].reshape(len(plan), -1))
    torch.testing.assert_close(out["traj_executed"], want)
    torch.testing.assert_close(out["loss_traj"], out["traj_prob"] + out["traj_best"] + out["traj_weighted"]
                               + out["traj_executed"])


@pytest.mark.parametrize("modes", [1, 3])
def test_waypoint_aux_trains_the_shared_decoder_and_leaves_the_plan_to_the_anchors(modes):
    from dell_rl.modules import outputs
    from dell_rl.objectives.trajectory import multi_path_loss

    frames = FRAMES.clone()
    plain, aux = dell_model(waypoint_modes=modes), dell_model(waypoint_modes=modes, waypoint_aux=True)
    # the same draw builds both (the waypoint head is built either way), only the loss differs
    torch.testing.assert_close(plain.scene_decoder.state_dict(), aux.scene_decoder.state_dict())
    out = aux(frames.clone())
    torch.testing.assert_close(out[keys.MODEL_WAYPOINTS], plain(frames.clone())[keys.MODEL_WAYPOINTS])
    assert out[outputs.MODEL_AUX_WAYPOINT_MODES].shape == (8, modes, 10, 2)
    loss = DeLLLoss(aux, sem_coef=0.0, det_coef=0.0)
    loss.eval()
    terms = loss(frames.clone())
    anchor = terms["traj_prob"] + terms["traj_best"] + terms["traj_weighted"]
    target = frames[keys.EXPERT_WAYPOINTS]
    if modes == 1:
        want = (out[outputs.MODEL_AUX_WAYPOINT_MODES][:, 0] - target).abs().mean()
    else:
        want = sum(multi_path_loss(out[outputs.MODEL_AUX_WAYPOINT_MODES],
                                   out[outputs.MODEL_AUX_WAYPOINT_MODE_LOGITS], target,
                                   aux.waypoint_head.anchors).values())
    torch.testing.assert_close(terms["loss_traj"], anchor + want)
    # the point of it: the trajectory loss reaches the shared scene decoder through the aux head
    def decoder_grad(model):
        model.zero_grad()
        lo = DeLLLoss(model, sem_coef=0.0, det_coef=0.0, speed_coef=0.0)
        lo(frames.clone())["loss_traj"].backward()
        return torch.sqrt(sum(p.grad.square().sum() for p in model.scene_decoder.parameters()
                              if p.grad is not None))
    assert decoder_grad(aux) > 10 * decoder_grad(plain)


def test_term_gradient_norms_say_which_term_reaches_which_part():
    from dell_rl.objectives import term_gradient_norms

    model = BaselineModel(TINY)
    loss = BaselineLoss(model, sem_coef=0.0, det_coef=0.0)
    model.compute_aux = False
    out = loss(FRAMES.clone())
    shared = list(model.scene_decoder.parameters())
    norms = term_gradient_norms(out, shared)
    assert set(norms) == {"loss_traj", "loss_speed"} and all(v > 0 for v in norms.values())
    # the speed head's own weights get nothing from the waypoint loss, and the graph survives
    assert term_gradient_norms(out, model.speed_head.parameters())["loss_traj"] == 0.0
    total_loss(out).backward()
    with pytest.raises(ValueError, match="no parameter requires a gradient"):
        term_gradient_norms(out, [torch.nn.Parameter(torch.zeros(1), requires_grad=False)])
