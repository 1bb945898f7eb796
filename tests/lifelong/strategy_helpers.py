"""Synthetic frames, a tiny model and a minimal trainer loop for the strategy tests."""

from __future__ import annotations

import torch
from tensordict import TensorDict

from dell_rl.data import keys
from dell_rl.lifelong import Stage, Strategy, TaskContext
from dell_rl.modules import BaselineModel, ModelConfig, semantic_grid_size
from dell_rl.objectives import BaselineLoss, total_loss


def tiny_model(seed: int = 0) -> BaselineModel:
    torch.manual_seed(seed)
    return BaselineModel(ModelConfig.from_size("tiny", architecture="baseline"))


def make_frames(n: int, task: int, seed: int = 0) -> TensorDict:
    """``n`` random frames of the contract (obs, expert, aux) labelled with ``task``."""
    g = torch.Generator().manual_seed(1000 * task + seed)
    spec = keys.ObservationSpec()
    shapes = spec.shapes()
    td = TensorDict({}, batch_size=[n])
    for key in (keys.OBS_BEV, keys.OBS_OBJECTS, keys.OBS_EGO):
        td.set(key, torch.rand(n, *shapes[key], generator=g))
    td.set(keys.EXPERT_WAYPOINTS, torch.cumsum(torch.rand(n, keys.NUM_WAYPOINTS, 2, generator=g), 1))
    td.set(keys.EXPERT_TARGET_SPEED, 30.0 * torch.rand(n, generator=g))
    h = semantic_grid_size(spec)
    td.set(keys.AUX_BEV_SEMANTIC, torch.randint(len(keys.BEV_SEMANTIC_CLASSES), (n, h, h), generator=g))
    td.set(keys.AUX_BOXES, torch.zeros(n, spec.max_objects, len(keys.BOX_FEATURES)))
    td.set(keys.AUX_BOXES_MASK, torch.zeros(n, spec.max_objects, dtype=torch.bool))
    td.set(keys.TASK, torch.full((n,), task, dtype=torch.long))
    return td


class FrameSource:
    """``len`` + ``[index_tensor]`` over an in-memory TensorDict (a TaskStorage stand-in)."""

    def __init__(self, td: TensorDict) -> None:
        self.td = td

    def __len__(self) -> int:
        return self.td.shape[0]

    def __getitem__(self, index) -> TensorDict:
        return self.td[index]


ABILITIES = ["EmgBrake", "TSign"]


def sources(n: int = 16) -> list[FrameSource]:
    return [FrameSource(make_frames(n, keys.task_id(a))) for a in ABILITIES]


def protocol(index: int) -> list[Stage]:
    if index == 0:
        return [Stage("aux", 1, aux_only=True), Stage("main", 1)]
    return [Stage("main", 1, train_backbone=False)]


def configure(model: BaselineModel, loss: BaselineLoss, stage: Stage) -> None:
    """The trainer's modes: frozen backbone in eval mode for later tasks, aux-only stage."""
    model.train()
    backbone = {id(p) for p in model.backbone_parameters()}
    for p in model.parameters():
        p.requires_grad_(stage.train_backbone or id(p) not in backbone)
    if not stage.train_backbone:
        for m in model.backbone_modules():
            m.eval()
    loss.sem_coef = loss.det_coef = loss.traj_coef = loss.speed_coef = 1.0
    if stage.aux_only:
        loss.traj_coef = loss.speed_coef = 0.0
    if not stage.train_backbone:
        loss.sem_coef = loss.det_coef = 0.0
    model.compute_aux = bool(loss.sem_coef or loss.det_coef)


def context(index: int, data, model, loss, seed: int = 0, stream=None) -> TaskContext:
    return TaskContext(index, ABILITIES[index], data, model, loss, seed, torch.device("cpu"),
                       list(ABILITIES[:index]), {"stream": dict(stream or {})})


def train_task(strategy: Strategy, ctx: TaskContext, *, batch_size: int = 8, lr: float = 1e-2,
               weight_decay: float = 0.0, on_step=None) -> list:
    """The trainer's hook order for one task; returns the batches the loss saw."""
    model, loss = ctx.model, ctx.loss
    strategy.before_task(ctx)
    stages = strategy.plan_task(ctx, protocol(ctx.index))
    seen, step = [], 0
    for s_idx, stage in enumerate(stages):
        configure(model, loss, stage)
        opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=lr,
                                weight_decay=weight_decay)
        strategy.before_stage(ctx, stage)
        for epoch in range(stage.epochs):
            perm = torch.randperm(len(ctx.data), generator=ctx.generator(s_idx, epoch))
            for b in range(0, len(perm) - 1, batch_size):
                batch = ctx.data[perm[b:b + batch_size]]
                batch = strategy.process_batch(ctx, batch, step)
                seen.append(batch)
                losses = loss(batch)
                for k, v in strategy.penalty(ctx, batch, losses).items():
                    losses.set(k, v)
                opt.zero_grad(set_to_none=True)
                total_loss(losses).backward()
                strategy.after_backward(ctx)
                opt.step()
                if on_step is not None:
                    on_step(stage, step, losses)
                step += 1
            configure(model, loss, stage)
            strategy.after_epoch(ctx, stage, epoch)
    strategy.after_task(ctx)
    model.eval()
    return seen


def run_stream(strategy: Strategy, model=None, data=None, **kwargs):
    """Two tasks through :func:`train_task`; returns ``(model, loss, data, batches per task)``."""
    model = model if model is not None else tiny_model()
    loss = BaselineLoss(model)
    data = data if data is not None else sources()
    strategy.setup(model)
    seen = []
    for i, d in enumerate(data):
        stream = {ABILITIES[j]: data[j] for j in range(i + 1)}
        seen.append(train_task(strategy, context(i, d, model, loss, stream=stream), **kwargs))
    return model, loss, data, seen


def plan_outputs(model: BaselineModel, obs: TensorDict) -> torch.Tensor:
    """Waypoints of the model in eval mode, no aux, no grad (what the policy computes)."""
    was, aux = model.training, model.compute_aux
    model.eval()
    model.compute_aux = False
    try:
        with torch.no_grad():
            return model(obs.clone(False)).get(keys.MODEL_WAYPOINTS)
    finally:
        model.train(was)
        model.compute_aux = aux
