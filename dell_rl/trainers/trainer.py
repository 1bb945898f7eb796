"""The lifelong trainer: one model, one strategy, tasks one after another, resumable at any epoch.

One task, top to bottom (:meth:`LifelongTrainer.train_task`)::

    strategy.before_task; refit.before_task (TKS on the task's expert waypoints)
    for stage in strategy.plan_task(protocol stages):     task 1: aux, main; later: main (frozen backbone)
        freeze / unfreeze the backbone; new AdamW + cosine schedule lr → lr_min (optimizer reset)
        strategy.before_stage; refit.before_stage (FKS on the current fused features)
        for epoch:
            for batch in a replay buffer over the task's frames (a seeded permutation):
                batch = strategy.process_batch(batch)
                losses = loss(batch) + strategy.penalty(batch)
                backward; strategy.after_backward; clip; step
            strategy.after_epoch; refit.after_epoch; checkpoint
    strategy.after_task; refit.after_task (DPMMs freeze the task's summaries)

With a ``dagger:`` section, DAgger rounds run after chosen main-stage epochs
(:mod:`dell_rl.trainers.dagger`) and the following epochs train on the aggregate.

Why a loop of our own and not ``torchrl.trainers.Trainer``: that trainer iterates a collector
and checkpoints its modules, but it has no notion of stages with their own optimizer, of a
frozen backbone, or of a position inside an offline epoch; an exact resume needs all three.
The loop keeps torchrl's pieces: the :class:`~torchrl.objectives.LossModule` losses, torchrl
loggers (``CSVLogger`` by default, ``TensorboardLogger``), and hook points named after
torchrl's (``before_stage`` ≈ ``pre_epoch``, ``after_epoch`` ≈ ``post_epoch``).

Batches: each epoch samples a torchrl ``TensorDictReplayBuffer`` over the task's frames
(:class:`ReplayBatches`: :func:`~dell_rl.data.stream.frames_buffer`, a
``SamplerWithoutReplacement``, one batch prefetched on a worker thread while the step runs).
One buffer per epoch reads whatever ``ctx.data`` is then: a task storage, a DAgger aggregate
(:class:`~dell_rl.data.stream.ConcatFrames`), or, for joint training, the union of every task.
Joint training walks that union as one permutation rather than a ``ReplayBufferEnsemble``
(:meth:`~dell_rl.data.stream.TaskStream.mixture`): an ensemble draws each batch as fixed chunks
of tasks picked at random, so an epoch would neither see every frame once nor mix tasks by
chance as the union does; experience replay adds its memory frames in ``process_batch``.

Determinism: the batch order of epoch ``e`` of stage ``s`` of task ``i`` is the permutation the
epoch's sampler draws from a generator seeded by ``(seed, i, s, e)`` (the buffer's
``generator``: ``torch.randperm`` on it, the same batches as slicing that permutation by
hand, :class:`IndexBatches`); strategies draw from ``ctx.generator``; the torch RNG state is
checkpointed. Checkpoints fall between epochs, where a sampler's whole state is that seed, so
they hold no sampler state: a resumed epoch builds its buffer from the seed again. A run killed
anywhere resumes from its last epoch checkpoint and ends with the same weights as an
uninterrupted one (same machine, same thread count).

Tasks 2..N: the backbone (perception, aux heads, scene decoder) is frozen, in eval mode, and
the auxiliary losses are skipped (with the heads that compute them frozen they have no
gradient to give). Its features do not change within such a stage, so they are computed once
per stage (and for the frames each DAgger round adds) and the steps plan from them
(:class:`~dell_rl.trainers.FrozenFeatures`, ``train.frozen_features``).

Under ``torchrun`` (:mod:`dell_rl.trainers.distributed`) every rank runs this loop on its shard
of each epoch's batches, with ``DistributedDataParallel`` around the loss (the strategy's
penalty included); rank 0 refits the DPMMs and broadcasts them, collects the DAgger rounds and
writes the checkpoints and logs; after each task every rank takes rank 0's strategy state.
``train.batch_size`` stays the global batch (each rank trains on ``batch_size / ranks`` frames),
and the statistics count the frames of every rank.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import SamplerWithoutReplacement
from tqdm.auto import tqdm

from dell_rl.data import keys
from dell_rl.data.stream import FrameRows, frames_buffer
from dell_rl.lifelong.strategy import Stage, Strategy, TaskContext
from dell_rl.modules import BaselineModel, DeLLModel
from dell_rl.objectives import BaselineLoss, DeLLLoss, total_loss
from dell_rl.trainers.checkpoint import CheckpointError
from dell_rl.trainers.config import TrainConfig
from dell_rl.trainers.dagger import DaggerRounds, round_epochs
from dell_rl.trainers.distributed import World, current_world, epoch_shard
from dell_rl.trainers.frozen_features import FrozenFeatures
from dell_rl.trainers.refit import KnowledgeSpaceRefit

__all__ = ["CosineSchedule", "IndexBatches", "LifelongTrainer", "LossStep", "ReplayBatches", "make_loss",
           "protocol_stages", "rank_batch_size", "resolve_device"]

logger = logging.getLogger(__name__)


def resolve_device(name: str) -> torch.device:
    """``"auto"`` → CUDA when available, else CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("train.device is 'cuda' but no CUDA device is visible; use 'auto' or 'cpu'")
    return torch.device(name)


def rank_batch_size(cfg: TrainConfig, world: World) -> int:
    """Frames each rank trains on per step: ``train.batch_size`` divided among ``world``'s
    ranks. Refuses a world size that does not divide it, or leaves a rank fewer than the 2
    frames batch norm needs (ValueError naming the fix).

    Example:
        >>> from dell_rl.trainers import TrainConfig
        >>> from dell_rl.trainers.distributed import World
        >>> rank_batch_size(TrainConfig(batch_size=32), World(rank=0, size=4))
        8
        >>> rank_batch_size(TrainConfig(batch_size=30), World(rank=0, size=4))
        Traceback (most recent call last):
        ...
        ValueError: train.batch_size=30 does not divide among 4 ranks (torchrun --nproc_per_node 4): ...
    """
    per_rank = world.rank_batch(cfg.batch_size)
    if world.distributed and per_rank < 2:
        raise ValueError(f"train.batch_size={cfg.batch_size} gives each of {world.size} ranks {per_rank} "
                         f"frame a step; batch norm needs 2: set train.batch_size >= {2 * world.size}")
    return per_rank


def make_loss(model: BaselineModel, cfg: TrainConfig | None = None):
    """:class:`DeLLLoss` for a DeLL model, :class:`BaselineLoss` otherwise; with ``cfg`` set up as
    the trainer trains it (aux terms scaled by ``aux_coef``, the speed loss's ``brake_weight``
    and ``start_weight``)."""
    loss = DeLLLoss(model) if isinstance(model, DeLLModel) else BaselineLoss(model)
    if cfg is not None:
        loss.sem_coef *= cfg.aux_coef
        loss.det_coef *= cfg.aux_coef
        loss.brake_weight = cfg.brake_weight
        loss.start_weight = cfg.start_weight
    return loss


def make_optimizer(params, cfg: TrainConfig) -> torch.optim.AdamW:
    """The AdamW of every stage: ``lr`` and ``weight_decay`` of ``cfg``, the fused kernel (one
    pass over all parameters instead of a Python loop per tensor; 3-5x faster on the CPU).

    Example:
        >>> import torch
        >>> from dell_rl.trainers import TrainConfig, make_optimizer
        >>> opt = make_optimizer(torch.nn.Linear(2, 2).parameters(), TrainConfig())
        >>> opt.defaults["fused"], opt.defaults["lr"]
        (True, 0.0003)
    """
    return torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)


def trainable_parameters(model: torch.nn.Module) -> dict[str, int]:
    """Trainable (``requires_grad``) parameter count of each direct child module of ``model``,
    children with none left out, and their ``"total"``.

    Example:
        >>> import torch
        >>> from dell_rl.trainers import trainable_parameters
        >>> net = torch.nn.Sequential(torch.nn.Linear(2, 3), torch.nn.Linear(3, 1))
        >>> net[0].requires_grad_(False)
        Linear(in_features=2, out_features=3, bias=True)
        >>> trainable_parameters(net)
        {'1': 4, 'total': 4}
    """
    counts = {name: sum(p.numel() for p in child.parameters() if p.requires_grad)
              for name, child in model.named_children()}
    counts = {k: v for k, v in counts.items() if v}
    counts["total"] = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return counts


def protocol_stages(index: int, cfg: TrainConfig, joint: bool = False) -> list[Stage]:
    """The paper's stages: task 1 (or joint training) aux-only then all losses; later tasks one
    stage with the backbone frozen."""
    if index == 0 or joint:
        first = [Stage("aux", cfg.epochs_aux, aux_only=True)] if cfg.epochs_aux else []
        return first + [Stage("main", cfg.epochs)]
    return [Stage("main", cfg.epochs, train_backbone=False)]


class LifelongTrainer:
    """Trains ``model`` task after task with ``strategy`` (module docstring).

    Args:
        model: a :class:`~dell_rl.modules.BaselineModel` or :class:`~dell_rl.modules.DeLLModel`.
        strategy: the lifelong strategy (its ``setup`` is called here).
        cfg: the ``train:`` section.
        seed: the run's seed (batch orders, refit subsamples, strategies' draws).
        log_dir: where the torchrl logger writes (None: no logger).
        save_checkpoint: called with the trainer's checkpoint payload after every epoch and at
            the end of each task; the caller adds its own parts and writes it.
        dagger: DAgger rounds to run during the main stage of every task
            (:mod:`dell_rl.trainers.dagger`), or None.
        progress: show a tqdm bar (loss, samples/s).
        batches: the batch source of an epoch, called as ``batches(data, batch_size, generator,
            keys)``: :class:`ReplayBatches` (torchrl replay buffers), or :class:`IndexBatches`,
            the index path it replaced (the same batches; ``benchmarks/batches.py`` times both).
            Under torchrun it is also given ``world=`` (only :class:`ReplayBatches` shards).

    Under torchrun every rank builds its trainer (the same model, seed and config); rank 0
    alone logs, shows progress and calls ``save_checkpoint``. :meth:`state_dict` is then a
    collective: every rank calls it at the same point.
    """

    def __init__(self, model: BaselineModel, strategy: Strategy, cfg: TrainConfig, *, seed: int = 0,
                 log_dir: str | Path | None = None,
                 save_checkpoint: Callable[[dict[str, Any]], None] | None = None,
                 dagger: DaggerRounds | None = None, progress: bool = True,
                 batches: Callable[..., Any] | None = None) -> None:
        self.cfg = cfg
        self.device = resolve_device(cfg.device)
        self.world = current_world(self.device)
        rank_batch_size(cfg, self.world)  # a world size that does not divide the batch fails now
        self.device = self.world.device(self.device)
        self.model = model.to(self.device)
        self.strategy = strategy
        self.seed = int(seed)
        self.loss = make_loss(self.model, cfg)
        self._coefs = {n: getattr(self.loss, n) for n in ("sem_coef", "det_coef", "traj_coef", "speed_coef")}
        r = cfg.refit
        self.refit = KnowledgeSpaceRefit(self.model, r.max_points, r.every_epoch, r.n_laps, r.batch_size,
                                         world=self.world)
        self.save_checkpoint = save_checkpoint
        self.dagger = dagger
        self.progress = progress and self.world.main
        self.batches = ReplayBatches if batches is None else batches
        #: the frozen perception's features of a frozen-backbone stage (``train.frozen_features``)
        self.features = FrozenFeatures(self.model) if cfg.frozen_features else None
        self.logger = _make_logger(cfg.logger, log_dir if self.world.main else None)
        self.global_step = 0
        strategy.setup(self.model)

    # --- state ---------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """The trainer's state (a collective under torchrun: rank 0's state, plus the world
        size and every rank's torch RNG state)."""
        state = {
            "model": self.model.state_dict(),
            "strategy": self.strategy.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "global_step": self.global_step,
            "refit_events": list(self.refit.events),
            "dagger": None if self.dagger is None else self.dagger.state_dict(),
        }
        if self.world.distributed:
            state.update(world_size=self.world.size, torch_rng_ranks=self.world.gather(state["torch_rng"]))
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Load a :meth:`state_dict`; a checkpoint of an ``N``-rank run resumes with ``N`` ranks
        only (each rank's batches and RNG state depend on it)."""
        written = int(state.get("world_size", 1))
        if written != self.world.size:
            how = ("without torchrun" if written == 1 else f"with torchrun --nproc_per_node {written}")
            raise CheckpointError(
                f"the checkpoint was written by a {written}-process run and this run has "
                f"{self.world.size}: resume it {how} (each rank's batches and RNG state depend on "
                "the number of processes)")
        self.model.load_state_dict(state["model"])
        self.strategy.load_state_dict(state["strategy"])
        torch.set_rng_state(state["torch_rng_ranks"][self.world.rank] if self.world.distributed
                            else state["torch_rng"])
        self.global_step = int(state["global_step"])
        self.refit.events = [tuple(e) for e in state["refit_events"]]
        if self.dagger is not None:
            self.dagger.load_state_dict(state["dagger"])

    # --- one task ------------------------------------------------------------------------------
    def train_task(self, index: int, ability: str, data, history: list[str], *,
                   stream: dict[str, Any] | None = None, resume: dict[str, Any] | None = None,
                   parts: dict[str, Any] | None = None) -> dict:
        """Learn one task from ``data`` (``len`` + ``[index_tensor]``); returns its statistics.

        Args:
            index: the task's position in the stream.
            ability: its name (``"joint"`` for joint training).
            data: its frames.
            history: abilities learned before it.
            stream: ability → frames of every task seen so far (for rehearsal strategies), put
                in ``ctx.state["stream"]``.
            resume: the ``"task_progress"`` entry of a checkpoint written during this task.
            parts: (joint training) ability → its expert frames, ``data`` read as one; the
                DAgger rounds then run on every one of these abilities.
        """
        need = 2 * self.world.size
        if len(data) < need:
            raise ValueError(f"task {ability} has {len(data)} frames; a task needs at least {need}"
                             + (f" with {self.world.size} ranks" if self.world.distributed else ""))
        expert = dict(parts) if parts else data
        if self.dagger is not None:
            data = self._aggregate(ability, expert)
        ctx = TaskContext(index, ability, data, self.model, self.loss, self.seed, self.device,
                          list(history), {"stream": {**(stream or {}), ability: data}, "expert": expert},
                          rank=self.world.rank, world_size=self.world.size)
        threads = torch.get_num_threads()
        if self.cfg.threads:
            torch.set_num_threads(self.cfg.threads)
        try:
            return self._train_task(ctx, resume)
        finally:
            torch.set_num_threads(threads)

    def _train_task(self, ctx: TaskContext, resume: dict | None) -> dict:
        joint = self.strategy.joint
        stages = self.strategy.plan_task(ctx, protocol_stages(ctx.index, self.cfg, joint))
        if resume is None:
            self.strategy.before_task(ctx)
            self.refit.before_task(ctx.index, ctx.data, ctx.generator(0, 0, 1))
            prog = {"stage": 0, "epoch": 0, "frames_seen": 0, "steps": 0, "wall_time_s": 0.0,
                    "stage_state": None}
        else:
            prog = dict(resume)
        t_start = time.perf_counter() - prog["wall_time_s"]
        trainable = prog.setdefault("trainable_params", {})
        for s_idx in range(prog["stage"], len(stages)):
            stage = stages[s_idx]
            self._configure(stage)
            if self.features is not None:
                self.features.clear()
            trainable[stage.name] = trainable_parameters(self.model)
            params = [p for p in self.model.parameters() if p.requires_grad]
            opt = make_optimizer(params, self.cfg)
            sched = CosineSchedule(opt, self.cfg.lr, self.cfg.lr_min, stage.epochs)
            resuming_stage = resume is not None and s_idx == prog["stage"] and prog["stage_state"]
            if resuming_stage:
                opt.load_state_dict(prog["stage_state"]["optimizer"])
                first_epoch = prog["epoch"]
            else:
                self.strategy.before_stage(ctx, stage)
                self.refit.before_stage(ctx.index, stage, ctx.data, ctx.generator(s_idx, 0, 2))
                first_epoch = 0
            for epoch in range(first_epoch, stage.epochs):
                stats = self._epoch(ctx, stage, s_idx, epoch, opt, sched, prog["steps"])
                prog["steps"] += stats["steps"]
                prog["frames_seen"] += stats["frames"]
                self._configure(stage)
                self.strategy.after_epoch(ctx, stage, epoch)
                self.refit.after_epoch(ctx.index, stage, ctx.data, ctx.generator(s_idx, epoch, 3))
                self._dagger_round(ctx, stage, epoch)
                self._log_epoch(ctx, stage, epoch, stats)
                last = epoch + 1 == stage.epochs
                prog.update(stage=s_idx + 1 if last else s_idx, epoch=0 if last else epoch + 1,
                            wall_time_s=time.perf_counter() - t_start,
                            stage_state=None if last else {"optimizer": opt.state_dict()})
                if not (last and s_idx + 1 == len(stages)):
                    self._checkpoint(ctx, prog)
        self.strategy.after_task(ctx)
        self._share_strategy()
        self.refit.after_task()
        self._restore_coefs()
        self.model.eval()
        return {
            "frames_seen": int(prog["frames_seen"]),
            "steps": int(prog["steps"]),
            "task_frames": len(ctx.data),
            "epochs": sum(s.epochs for s in stages),
            "stages": [s.name for s in stages],
            "wall_time_s": time.perf_counter() - t_start,
            "knowledge_spaces": self.refit.sizes(),
            "trainable_params": trainable,
        }

    def _aggregate(self, ability: str, expert):
        """The expert frames plus the DAgger frames of ``ability``, or of every ability of a
        joint task (``expert`` then maps each to its expert frames)."""
        if isinstance(expert, dict):
            return self.dagger.aggregate_parts(expert)
        return self.dagger.aggregate(ability, expert)

    def _dagger_round(self, ctx: TaskContext, stage: Stage, epoch: int) -> None:
        """A DAgger round after this epoch if the schedule says so; then train on the aggregate."""
        if self.dagger is None or stage.name != "main":
            return
        schedule = round_epochs(self.dagger.cfg, stage.epochs)
        expert = ctx.state["expert"]
        abilities = list(expert) if isinstance(expert, dict) else [ctx.ability]
        done = min(self.dagger.rounds_done(a) for a in abilities)
        if done >= len(schedule) or schedule[done] != epoch + 1:
            return
        records = None
        if self.world.main:  # rank 0 drives and writes the rounds; the others wait for its frames
            policy = self.strategy.eval_policy(self.model.driving_copy())
            records = [self.dagger.run_round(a, done, policy, progress=self.progress) for a in abilities]
        records = self.world.broadcast(records)
        if not self.world.main:
            self.dagger.records.extend(records)
        ctx.data = self._aggregate(ctx.ability, expert)
        ctx.state["stream"][ctx.ability] = ctx.data
        if self.features is not None and isinstance(expert, dict):
            self.features.clear()  # a joint aggregate grows inside, not at its end
        self.refit.after_new_data(ctx.index, ctx.data, ctx.generator(100 + done))
        self._configure(stage)

    def _checkpoint(self, ctx: TaskContext, prog: dict) -> None:
        if self.save_checkpoint is None:
            return
        payload = {"trainer": self.state_dict(), "task_progress": {"index": ctx.index, **prog}}
        if self.world.main:
            self.save_checkpoint(payload)
        self.world.barrier()

    def _share_strategy(self) -> None:
        """Every rank takes rank 0's strategy state (an EWC Fisher, PackNet masks, an ER memory,
        an LwF teacher), so the ranks cannot drift apart through a strategy's own arithmetic."""
        if not self.world.distributed:
            return
        state = self.world.broadcast(self.strategy.state_dict() if self.world.main else None)
        if not self.world.main:
            self.strategy.load_state_dict(state)

    # --- one epoch -----------------------------------------------------------------------------
    def _epoch(self, ctx: TaskContext, stage: Stage, s_idx: int, epoch: int, opt, sched,
               step0: int) -> dict:
        wanted = list(dict.fromkeys([*self.loss.in_keys, keys.TASK]))
        cached = self.features is not None and not stage.train_backbone
        source = ctx.data
        if cached:
            with self._autocast():
                source = self.features.frames(ctx.data)
            wanted.append(keys.MODEL_FUSED)
        shard = {"world": self.world} if self.world.distributed else {}
        batches = self.batches(source, self.cfg.batch_size, ctx.generator(s_idx, epoch), wanted, **shard)
        n_batches = len(batches)
        if self.cfg.epoch_frames:
            n_batches = min(n_batches, self.cfg.epoch_frames // self.cfg.batch_size)
        # stages that train the backbone leave parts of it without gradient (the aux stage: the
        # planning part; the last fusion layer's object branch feeds nothing); frozen ones do not
        step = self.world.wrap(LossStep(self.loss, self.strategy, ctx), find_unused_parameters=stage.train_backbone)
        params = [p for g in opt.param_groups for p in g["params"]]
        frames = steps = 0
        sums: dict[str, float] = {}
        t0 = time.perf_counter()
        bar = tqdm(total=n_batches, desc=f"{ctx.ability} {stage.name} {epoch + 1}/{stage.epochs}",
                   unit="batch", disable=not self.progress, dynamic_ncols=True, leave=False)
        try:
            for b, batch in zip(range(n_batches), batches, strict=False):
                batch = batch.to(self.device)
                if cached:
                    batch, fused = self.features.take(batch)
                batch = self.strategy.process_batch(ctx, batch, step0 + steps)
                with self._autocast(), self.model.reading_fused(cached):
                    if cached:
                        batch = self.features.attach(batch, fused)
                    losses = TensorDict(step(batch), batch_size=[])
                    total = total_loss(losses)
                if not torch.isfinite(total):
                    raise FloatingPointError(
                        f"non-finite loss at {ctx.ability} {stage.name} epoch {epoch} batch {b}: "
                        f"{ {k: float(v) for k, v in losses.items()} }; lower train.lr")
                opt.zero_grad(set_to_none=True)
                total.backward()
                self.strategy.after_backward(ctx)
                if self.cfg.grad_clip:
                    torch.nn.utils.clip_grad_norm_(params, self.cfg.grad_clip)
                sched.set(epoch + b / n_batches)
                opt.step()
                steps += 1
                frames += batch.numel() * self.world.size  # every rank's step has this many frames
                self.global_step += 1
                for k, v in losses.items():
                    sums[k] = sums.get(k, 0.0) + float(v.detach())
                sums["loss"] = sums.get("loss", 0.0) + float(total.detach())
                if self.logger is not None and self.global_step % self.cfg.log_every == 0:
                    for k, v in losses.items():
                        self.logger.log_scalar(f"train/{k}", float(v.detach()), step=self.global_step)
                    self.logger.log_scalar("train/loss", float(total.detach()), step=self.global_step)
                    self.logger.log_scalar("train/lr", sched.lr, step=self.global_step)
                rate = frames / max(time.perf_counter() - t0, 1e-9)
                bar.set_postfix(loss=f"{sums['loss'] / steps:.3f}", samples_s=f"{rate:.0f}", refresh=False)
                bar.update(1)
        finally:
            batches.close()
            bar.close()
            del step  # a DDP wrapper lives for one epoch
        self.world.average_batch_norm(self.model)
        wall = time.perf_counter() - t0
        return {"steps": steps, "frames": frames, "wall_time_s": wall,
                "mean": {k: v / max(steps, 1) for k, v in sums.items()}}

    def _autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.cfg.precision == "bf16")

    def _log_epoch(self, ctx: TaskContext, stage: Stage, epoch: int, stats: dict) -> None:
        mean = stats["mean"]
        logger.info("%s %s epoch %d: loss %.4f ade %.3f (%.0f samples/s)", ctx.ability, stage.name,
                    epoch, mean.get("loss", math.nan), mean.get("ade", math.nan),
                    stats["frames"] / max(stats["wall_time_s"], 1e-9))
        if self.logger is None:
            return
        for k, v in mean.items():
            self.logger.log_scalar(f"epoch/{k}", v, step=self.global_step)
        self.logger.log_scalar("epoch/samples_per_s", stats["frames"] / max(stats["wall_time_s"], 1e-9),
                               step=self.global_step)
        sizes = self.refit.sizes()
        for name, value in (sizes or {}).items():
            self.logger.log_scalar(f"knowledge/{name}", value, step=self.global_step)

    # --- modes ---------------------------------------------------------------------------------
    def _configure(self, stage: Stage) -> None:
        """Trainable parts, train/eval modes and loss terms of ``stage``."""
        self.model.train()
        frozen = self.model.frozen_in_later_tasks()
        fixed = {id(p) for m in frozen for p in m.parameters()}
        for p in self.model.parameters():
            p.requires_grad_(stage.train_backbone or id(p) not in fixed)
        if not stage.train_backbone:
            for m in frozen:
                m.eval()
        self._restore_coefs()
        if stage.aux_only:
            self.loss.traj_coef = self.loss.speed_coef = 0.0
        if not stage.train_backbone:
            self.loss.sem_coef = self.loss.det_coef = 0.0
        self.model.compute_aux = bool(self.loss.sem_coef or self.loss.det_coef)

    def _restore_coefs(self) -> None:
        for name, value in self._coefs.items():
            setattr(self.loss, name, value)
        self.model.compute_aux = True


class LossStep(nn.Module):
    """One step's loss terms: ``loss(batch)`` and the strategy's ``penalty`` (EWC, LwF), as a
    dict of tensors: the module the trainer wraps in ``DistributedDataParallel`` under
    torchrun, so that the all-reduced gradients include the penalty's.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from dell_rl.lifelong import Strategy, TaskContext
        >>> class Square(torch.nn.Module):
        ...     def __init__(self):
        ...         super().__init__(); self.w = torch.nn.Parameter(torch.ones(()))
        ...     def forward(self, td):
        ...         return TensorDict({"loss_sq": (self.w * td["x"]).pow(2).mean()}, [])
        >>> out = LossStep(Square(), Strategy(), TaskContext(0, "EmgBrake", None, None, None))(
        ...     TensorDict({"x": torch.tensor([1.0, 3.0])}, [2]))
        >>> {k: v.item() for k, v in out.items()}
        {'loss_sq': 5.0}
    """

    def __init__(self, loss: nn.Module, strategy: Strategy, ctx: TaskContext) -> None:
        super().__init__()
        self.loss = loss
        self.strategy, self.ctx = strategy, ctx  # not modules: a teacher's weights stay out of DDP

    def forward(self, batch) -> dict[str, torch.Tensor]:
        losses = self.loss(batch)
        for k, v in self.strategy.penalty(self.ctx, batch, losses).items():
            losses.set(k, v)
        return dict(losses.items())


class CosineSchedule:
    """The learning rate of a stage as a function of its progress: cosine from ``lr`` to
    ``lr_min`` over ``epochs`` epochs, set before every optimizer step.

    Progress is counted in epochs (``epoch + batch / batches``), not in steps, so a stage whose
    data grows with DAgger rounds still ends its schedule at its last epoch, and a resumed stage
    needs no scheduler state (the position in the stage fixes the rate).

    Example:
        >>> import torch
        >>> opt = torch.optim.SGD(torch.nn.Linear(1, 1).parameters(), lr=1.0)
        >>> sched = CosineSchedule(opt, lr=1e-3, lr_min=1e-5, epochs=4)
        >>> [round(sched.set(e), 6) for e in (0, 2, 4)]
        [0.001, 0.000505, 1e-05]
        >>> opt.param_groups[0]["lr"]
        1e-05
    """

    def __init__(self, optimizer: torch.optim.Optimizer, lr: float, lr_min: float, epochs: int) -> None:
        self.optimizer, self.lr_max, self.lr_min, self.epochs = optimizer, float(lr), float(lr_min), max(1, int(epochs))
        self.lr = self.set(0.0)

    def set(self, progress: float) -> float:
        """Set (and return) the rate at ``progress`` epochs into the stage."""
        frac = min(max(progress / self.epochs, 0.0), 1.0)
        self.lr = self.lr_min + (self.lr_max - self.lr_min) * 0.5 * (1.0 + math.cos(math.pi * frac))
        for group in self.optimizer.param_groups:
            group["lr"] = self.lr
        return self.lr


class ReplayBatches:
    """The batches of one epoch, sampled from a torchrl replay buffer over ``data``.

    A :func:`~dell_rl.data.stream.frames_buffer` (``SamplerWithoutReplacement``, the sampler's
    permutation drawn from ``generator``) sampled :func:`_num_batches` times: full batches of
    ``batch_size``, then the rest unless it is a single frame (batch norm needs two). torchrl's
    ``prefetch`` gathers the next batch on a worker thread while the current one trains (the
    memmap copies release the GIL); one worker, so batches come out in the sampler's order.
    Only the ``keys`` the loss needs are kept (the buffer's ``index`` entry is dropped).

    The buffer lives for one epoch: a new epoch (or a resumed one) reads ``data`` as it is then
    and seeds its sampler afresh, so no sampler state needs to outlive the epoch.

    Under torchrun (``world`` of several ranks) the buffer walks, in order, this rank's shard
    of the epoch's permutation (:func:`~dell_rl.trainers.distributed.epoch_shard`: its slice of
    every global batch, ``batch_size / ranks`` frames a step, the same number of steps on
    every rank).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from dell_rl.trainers.distributed import World
        >>> data = TensorDict({"x": torch.arange(5), "y": torch.zeros(5)}, [5])
        >>> batches = ReplayBatches(data, 2, torch.Generator().manual_seed(0), ["x"])
        >>> len(batches), [(b["x"].tolist(), list(b.keys())) for b in batches]  # frame 2 alone: dropped
        (2, [([4, 0], ['x']), ([1, 3], ['x'])])
        >>> batches.close()
        >>> batches = ReplayBatches(data, 2, torch.Generator().manual_seed(0), ["x"], world=World(1, 2))
        >>> [b["x"].tolist() for b in batches]  # rank 1 of 2: the second frame of each batch
        [[0], [3]]
        >>> batches.close()
    """

    def __init__(self, data, batch_size: int, generator: torch.Generator, keys: list, prefetch: int = 1,
                 world: World | None = None) -> None:
        self.keys = list(keys)
        if world is None or not world.distributed:
            self.n_batches = _num_batches(len(data), batch_size)
            self.buffer = frames_buffer(data, batch_size, generator=generator, prefetch=prefetch)
            return
        rows, per_rank, self.n_batches = epoch_shard(len(data), batch_size, generator, world)
        self.buffer = frames_buffer(FrameRows(data, rows), per_rank, prefetch=prefetch,
                                    sampler=SamplerWithoutReplacement(drop_last=False, shuffle=False))

    def __len__(self) -> int:
        return self.n_batches

    def __iter__(self):
        for _ in range(self.n_batches):
            yield self.buffer.sample().select(*self.keys, strict=False)

    def close(self) -> None:
        self.buffer.shutdown()


class IndexBatches:
    """The batches of one epoch as :class:`ReplayBatches` draws them, by hand: the permutation
    ``torch.randperm(len(data), generator=generator)`` cut into batches, each gathered with
    ``data[index]`` on a worker thread, ``depth`` batches ahead.

    The index path the trainer used before its replay buffers, kept as their reference: it
    gives the same batches in the same order (a test pins it) and ``benchmarks/batches.py``
    times the two in one run.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> data = TensorDict({"x": torch.arange(5), "y": torch.zeros(5)}, [5])
        >>> batches = IndexBatches(data, 2, torch.Generator().manual_seed(0), ["x"])
        >>> len(batches), [(b["x"].tolist(), list(b.keys())) for b in batches]  # frame 2 alone: dropped
        (2, [([4, 0], ['x']), ([1, 3], ['x'])])
        >>> batches.close()
    """

    def __init__(self, data, batch_size: int, generator: torch.Generator, keys: list, depth: int = 2) -> None:
        from concurrent.futures import ThreadPoolExecutor

        perm = torch.randperm(len(data), generator=generator)
        self.indices = [perm[b * batch_size:(b + 1) * batch_size] for b in range(_num_batches(len(data), batch_size))]
        self.data, self.keys, self.depth = data, list(keys), int(depth)
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dell-batches")

    def __len__(self) -> int:
        return len(self.indices)

    def _gather(self, index: torch.Tensor):
        return self.data[index].select(*self.keys, strict=False)

    def __iter__(self):
        pending = [self.pool.submit(self._gather, i) for i in self.indices[: self.depth]]
        for k in range(len(self.indices)):
            batch = pending.pop(0).result()
            if k + self.depth < len(self.indices):
                pending.append(self.pool.submit(self._gather, self.indices[k + self.depth]))
            yield batch

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


def _num_batches(n: int, batch_size: int) -> int:
    """Batches per epoch; a last batch of one frame is dropped (batch norm needs two)."""
    full, rest = divmod(n, batch_size)
    return full + (1 if rest >= 2 else 0)


def _make_logger(kind: str, log_dir: str | Path | None):
    if kind == "none" or log_dir is None:
        return None
    log_dir = Path(log_dir)
    if kind == "csv":
        from torchrl.record.loggers.csv import CSVLogger

        return CSVLogger(exp_name="train", log_dir=str(log_dir))
    try:
        from torchrl.record.loggers.tensorboard import TensorboardLogger

        return TensorboardLogger(exp_name="train", log_dir=str(log_dir))
    except ImportError as err:  # pragma: no cover - depends on the optional extra
        raise ImportError(
            "train.logger: tensorboard needs the tensorboard package: pip install 'dell-rl[tensorboard]'"
        ) from err

