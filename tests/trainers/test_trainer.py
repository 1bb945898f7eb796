"""The lifelong trainer on a tiny model and synthetic frames: stages, freezing, hooks, resume."""

import copy
import dataclasses

import pytest
import torch
from tensordict import TensorDict

from dell_rl.data import keys
from dell_rl.lifelong import Stage, Strategy
from dell_rl.modules import ModelConfig, make_model, semantic_grid_size
from dell_rl.trainers import LifelongTrainer, TrainConfig

SPEC = keys.ObservationSpec(bev_size=32, max_objects=8)


def frames(n: int, task: int) -> TensorDict:
    g = torch.Generator().manual_seed(task)
    shapes = SPEC.shapes()
    td = TensorDict({}, batch_size=[n])
    for key in (keys.OBS_BEV, keys.OBS_OBJECTS, keys.OBS_EGO):
        td.set(key, torch.rand(n, *shapes[key], generator=g))
    # two clusters of plans so the trajectory space has something to find
    steps = torch.arange(1.0, keys.NUM_WAYPOINTS + 1)
    wp = torch.stack([2.5 * steps, torch.zeros_like(steps)], -1).repeat(n, 1, 1)
    wp[: n // 2, :, 1] += 0.8 * steps  # half the plans turn left
    wp += 0.1 * torch.randn(n, keys.NUM_WAYPOINTS, 2, generator=g)
    td.set(keys.EXPERT_WAYPOINTS, wp)
    td.set(keys.EXPERT_TARGET_SPEED, 30.0 * torch.rand(n, generator=g))
    h = semantic_grid_size(SPEC)
    td.set(keys.AUX_BEV_SEMANTIC, torch.randint(len(keys.BEV_SEMANTIC_CLASSES), (n, h, h), generator=g))
    td.set(keys.AUX_BOXES, torch.zeros(n, SPEC.max_objects, len(keys.BOX_FEATURES)))
    td.set(keys.AUX_BOXES_MASK, torch.zeros(n, SPEC.max_objects, dtype=torch.bool))
    td.set(keys.TASK, torch.full((n,), task, dtype=torch.long))
    return td


def model(arch: str = "baseline"):
    torch.manual_seed(0)
    return make_model(ModelConfig.from_size("tiny", architecture=arch), SPEC)


CFG = TrainConfig(batch_size=8, epochs_aux=1, epochs=2, logger="none", threads=1)


def snapshot(params):
    return [p.detach().clone() for p in params]


class Recorder(Strategy):
    def __init__(self):
        super().__init__()
        self.calls = []

    def before_task(self, ctx):
        self.calls.append(("before_task", ctx.index))

    def before_stage(self, ctx, stage):
        self.calls.append(("before_stage", stage.name))

    def process_batch(self, ctx, batch, step):
        self.calls.append(("batch", step))
        return batch

    def after_epoch(self, ctx, stage, epoch):
        self.calls.append(("after_epoch", stage.name, epoch))

    def after_task(self, ctx):
        self.calls.append(("after_task", ctx.index))


@pytest.mark.parametrize("arch", ["baseline", "dell"])
def test_task_one_two_stages_then_frozen_backbone_and_hook_order(arch):
    """Task 2 moves neither the backbone's weights nor its batch-norm statistics (DeLL's
    feature-space refit at the stage's start once woke them for an epoch)."""
    m = model(arch)
    rec = Recorder()
    trainer = LifelongTrainer(m, rec, CFG, progress=False)
    stats = trainer.train_task(0, "EmgBrake", frames(20, 0), [])
    assert stats["stages"] == ["aux", "main"] and stats["frames_seen"] == 3 * 20
    seq = [c for c in rec.calls if c[0] != "batch"]
    assert seq == [("before_task", 0), ("before_stage", "aux"), ("after_epoch", "aux", 0),
                   ("before_stage", "main"), ("after_epoch", "main", 0), ("after_epoch", "main", 1),
                   ("after_task", 0)]
    assert [c[1] for c in rec.calls if c[0] == "batch"] == list(range(9))  # 3 epochs x 3 batches
    backbone = snapshot(m.backbone_parameters())
    bn = [b.clone() for n, b in m.backbone.named_buffers() if "running" in n]
    head = snapshot(m.head_parameters())
    trainer.train_task(1, "TSign", frames(20, 1), ["EmgBrake"])
    assert all(torch.equal(a, b) for a, b in zip(backbone, m.backbone_parameters(), strict=True))
    assert bn and all(torch.equal(a, b) for a, b in zip(
        bn, [b for n, b in m.backbone.named_buffers() if "running" in n], strict=True))
    assert not all(torch.equal(a, b) for a, b in zip(head, m.head_parameters(), strict=True))


def test_later_tasks_heads_only_keeps_dells_planning_modules_from_task_one():
    """Issue 21's deviation 4: with the switch, task 2 trains DeLL's logit, offset and speed
    heads alone; FFEM, TFEM and the planner's embedding, layers and norm keep task 1's weights."""
    torch.manual_seed(0)
    m = make_model(ModelConfig.from_size("tiny", architecture="dell", later_tasks_heads_only=True), SPEC)
    trainer = LifelongTrainer(m, Strategy(), CFG, progress=False)
    trainer.train_task(0, "EmgBrake", frames(20, 0), [])
    dec = m.trajectory_decoder
    kept = [m.ffem, m.tfem, dec.embed, dec.layers, dec.norm]
    moved = [dec.offset_head, m.speed_head]  # (the logit head trains too; on these frames its
    before = [snapshot(mod.parameters()) for mod in kept + moved]  # softmax may see one anchor)
    stats = trainer.train_task(1, "TSign", frames(20, 1), ["EmgBrake"])
    after = [list(mod.parameters()) for mod in kept + moved]
    same = [all(torch.equal(a, b) for a, b in zip(x, y, strict=True)) for x, y in zip(before, after, strict=True)]
    assert same == [True] * len(kept) + [False] * len(moved)
    heads = sum(p.numel() for mod in [dec.logit_head, *moved] for p in mod.parameters())
    assert stats["trainable_params"]["main"]["total"] == heads
    base = make_model(ModelConfig.from_size("tiny", architecture="baseline", later_tasks_heads_only=True), SPEC)
    assert base.frozen_in_later_tasks() == base.backbone_modules()  # no effect on the baseline


def test_aux_stage_trains_only_the_perception():
    class AuxOnly(Strategy):
        def plan_task(self, ctx, stages):
            return [Stage("aux", 1, aux_only=True)]

    m = model()
    heads = snapshot([*m.waypoint_head.parameters(), *m.speed_head.parameters()])
    backbone = snapshot(m.backbone_parameters())
    LifelongTrainer(m, AuxOnly(), CFG, progress=False).train_task(0, "EmgBrake", frames(16, 0), [])
    assert all(torch.equal(a, b) for a, b in zip(
        heads, [*m.waypoint_head.parameters(), *m.speed_head.parameters()], strict=True))
    assert not all(torch.equal(a, b) for a, b in zip(backbone, m.backbone_parameters(), strict=True))


def test_aux_coef_zero_trains_the_plan_without_the_aux_heads():
    m = model()
    aux = snapshot(m.aux_heads.parameters())
    cfg = TrainConfig(batch_size=8, epochs_aux=0, epochs=1, logger="none", threads=1, aux_coef=0.0)
    trainer = LifelongTrainer(m, Strategy(), cfg, progress=False)
    assert trainer.loss.sem_coef == trainer.loss.det_coef == 0.0
    stats = trainer.train_task(0, "EmgBrake", frames(16, 0), [])
    assert stats["stages"] == ["main"]
    assert all(torch.equal(a, b) for a, b in zip(aux, m.aux_heads.parameters(), strict=True))
    with pytest.raises(ValueError, match="aux-only stage would train nothing"):
        TrainConfig(epochs_aux=1, aux_coef=0.0)


def test_brake_weight_reaches_the_loss():
    cfg = TrainConfig(batch_size=8, epochs=1, logger="none", threads=1, brake_weight=4.0, start_weight=2.0)
    loss = LifelongTrainer(model(), Strategy(), cfg, progress=False).loss
    assert (loss.brake_weight, loss.start_weight) == (4.0, 2.0)
    with pytest.raises(ValueError, match="train.brake_weight"):
        TrainConfig(brake_weight=-1.0)
    with pytest.raises(ValueError, match="train.start_weight"):
        TrainConfig(start_weight=-1.0)


@pytest.mark.parametrize("arch", ["baseline", "dell"])
def test_resume_from_an_epoch_checkpoint_gives_the_same_weights(arch):
    data = frames(24, 0)
    saved = []
    m = model(arch)
    LifelongTrainer(m, Strategy(), CFG, save_checkpoint=lambda p: saved.append(copy.deepcopy(p)),
                    progress=False).train_task(0, "EmgBrake", data, [])
    # checkpoints after aux epoch 0 and main epoch 0 (none after the task's last epoch)
    assert [p["task_progress"]["stage"] for p in saved] == [1, 1]
    assert [p["task_progress"]["epoch"] for p in saved] == [0, 1]
    for ckpt in saved:
        m2 = model(arch)
        t2 = LifelongTrainer(m2, Strategy(), CFG, progress=False)
        t2.load_state_dict(ckpt["trainer"])
        t2.train_task(0, "EmgBrake", data, [], resume=ckpt["task_progress"])
        for (name, a), b in zip(m.state_dict().items(), m2.state_dict().values(), strict=True):
            if isinstance(a, torch.Tensor):
                assert torch.equal(a, b), name


def test_dell_refits_knowledge_spaces_between_epochs():
    m = model("dell")
    trainer = LifelongTrainer(m, Strategy(), CFG, progress=False)
    stats = trainer.train_task(0, "EmgBrake", frames(40, 0), [])
    assert stats["knowledge_spaces"]["K_t"] >= 1 and stats["knowledge_spaces"]["K_f"] >= 1
    events = [e[0] for e in trainer.refit.events]
    # TKS at the task's start; FKS at the main stage's start and after both its epochs
    assert events == ["trajectory", "feature", "feature", "feature"]
    trainer.train_task(1, "TSign", frames(40, 1), ["EmgBrake"])
    events = [e[0] for e in trainer.refit.events[4:]]
    assert events == ["trajectory", "feature"]  # frozen backbone: features refit once


class BatchRecorder(Strategy):
    def __init__(self):
        super().__init__()
        self.batches = []

    def process_batch(self, ctx, batch, step):
        self.batches.append(batch[keys.OBS_EGO][:, 0].clone())
        return batch


def test_epoch_frames_trains_the_first_batches_of_each_epochs_permutation():
    data = frames(40, 0)  # 5 batches of 8 an epoch
    full, capped = BatchRecorder(), BatchRecorder()
    LifelongTrainer(model(), full, CFG, progress=False).train_task(0, "EmgBrake", data, [])
    cfg = dataclasses.replace(CFG, epoch_frames=20)  # 20 // 8: two batches an epoch
    stats = LifelongTrainer(model(), capped, cfg, progress=False).train_task(0, "EmgBrake", data, [])
    assert stats["frames_seen"] == 3 * 16 and len(capped.batches) == 6
    # the aux epoch's two batches are the uncapped aux epoch's first two
    assert all(torch.equal(a, b) for a, b in zip(capped.batches[:2], full.batches[:2], strict=True))


def test_epoch_frames_above_the_data_changes_nothing():
    weights = []
    for cap in (0, 40):
        m = model("dell")
        LifelongTrainer(m, Strategy(), dataclasses.replace(CFG, epoch_frames=cap),
                        progress=False).train_task(0, "EmgBrake", frames(40, 0), [])
        weights.append(m.state_dict())
    for name, a in weights[0].items():
        if isinstance(a, torch.Tensor):
            assert torch.equal(a, weights[1][name]), name
    with pytest.raises(ValueError, match="train.epoch_frames must be 0"):
        TrainConfig(batch_size=8, epoch_frames=4)


def test_a_task_needs_frames():
    with pytest.raises(ValueError, match="at least 2"):
        LifelongTrainer(model(), Strategy(), CFG, progress=False).train_task(0, "EmgBrake", frames(1, 0), [])


@pytest.mark.parametrize("arch", ["baseline", "dell"])
def test_bf16_precision_runs_the_forward_in_bfloat16_and_keeps_fp32_weights(arch):
    cfg = TrainConfig(batch_size=8, epochs_aux=1, epochs=1, logger="none", threads=1)
    weights = {}
    for precision in ("fp32", "bf16"):
        m = model(arch)
        seen = set()  # output dtypes of the Linear layers while training
        def record(mod, args, out, seen=seen):
            if mod.training:
                seen.add(out.dtype)

        hooks = [mod.register_forward_hook(record) for mod in m.modules() if isinstance(mod, torch.nn.Linear)]
        trainer = LifelongTrainer(m, Strategy(), dataclasses.replace(cfg, precision=precision), progress=False)
        stats = trainer.train_task(0, "EmgBrake", frames(16, 0), [])
        for hook in hooks:
            hook.remove()
        assert stats["frames_seen"] == 2 * 16
        assert all(p.dtype == torch.float32 and torch.isfinite(p).all() for p in m.parameters())
        assert seen == ({torch.bfloat16} if precision == "bf16" else {torch.float32})
        weights[precision] = snapshot(m.head_parameters())
    assert not all(torch.equal(a, b) for a, b in zip(weights["fp32"], weights["bf16"], strict=True))
    with pytest.raises(ValueError, match="train.precision must be fp32 or bf16"):
        TrainConfig(precision="fp16")
