"""Experience replay (``er``): a reservoir memory over the stream, replayed in every batch.

The memory is a uniform sample without replacement of *every frame seen so far* in the stream,
of at most ``memory_frames`` frames (Avalanche's reservoir storage policy: each frame gets a
random priority when its task ends and the memory keeps the highest priorities, which is the
same distribution as the classic reservoir algorithm). It is filled in :meth:`after_task`, so
task ``t`` replays the frames of tasks ``0..t-1``.

Keeping the highest priorities is what torchrl's ``TensorDictMaxValueWriter`` (``rank_key`` the
priority) keeps in a buffer of ``memory_frames`` slots (a test checks the two hold the same
frames), but the memory does not use it: its ``extend`` walks the offered frames one by one in
Python (about 19 s for a 20 K-frame task on a 2-core CPU, against a millisecond for one
``torch.topk`` over the old and new priorities), its ``state_dict`` raises
``NotImplementedError`` (its heap goes to disk through ``dumps`` only, not into a checkpoint
payload), and the slots it fills depend on the order frames were offered, where the replay
draws below need the memory in one fixed order (highest priority first).

Replay: each batch of ``B`` current frames gets ``B_mem = round(B · f / (1 − f))`` memory
frames concatenated to it (``f = replay_fraction``), so memory frames are a fraction ``f`` of
the combined batch (``f = 0.5``: as many memory frames as current ones, Avalanche's
``ReplayPlugin`` default). Memory frames carry their stored expert labels like any frame. (A
``ReplayBufferEnsemble`` of the task and the memory would not give this batch: it fills each
batch with equal chunks of buffers it picks at random, so the memory's share would vary.)

The memory holds references ``(task index, row)`` into the earlier tasks' frame sources, not
frames (a frame is ~120 KB); the state (checkpoints) holds the references, the abilities of the
stream indices and the reservoir's priorities and counters, not the sources. The sources are
picked up from every context the hooks see (:meth:`before_task`, :meth:`process_batch`,
:meth:`after_task`): ``ctx.data`` under ``ctx.ability``, and the mapping
``ctx.state["stream"]`` (ability → frames of every task seen so far) that
:class:`~dell_rl.trainers.LifelongTrainer` provides, which is what a resumed run (whose trainer
skips ``before_task``) relies on. Other drivers can call ``strategy.attach({ability: source})``;
as a last resort a :class:`~dell_rl.data.storage.TaskStorage` is re-opened from the directory
recorded in the state.

All randomness comes from :meth:`TaskContext.generator`: the priorities from
``ctx.generator(salt)`` of the task that ends, the replayed rows from
``ctx.generator(salt, step)``, so a resumed run draws the same batches.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from dell_rl.lifelong import TaskContext, make_strategy
    >>> def frames(task):
    ...     return TensorDict({"x": torch.rand(100), "task": torch.full((100,), task)}, [100])
    >>> er = make_strategy("er", {"memory_frames": 10})
    >>> ctx = TaskContext(0, "EmgBrake", frames(0), model=None, loss=None)
    >>> er.before_task(ctx); er.after_task(ctx)
    >>> len(er.memory)
    10
    >>> ctx1 = TaskContext(1, "TSign", frames(1), model=None, loss=None, history=["EmgBrake"])
    >>> er.before_task(ctx1)
    >>> batch = er.process_batch(ctx1, ctx1.data[:8], step=0)
    >>> batch.shape, batch["task"].tolist()
    (torch.Size([16]), [1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0])
    >>> er.cost()["extra_frames"]
    8
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase

from dell_rl.lifelong.strategy import Strategy, StrategyConfig, TaskContext

__all__ = ["ExperienceReplay", "ExperienceReplayConfig"]

_SALT = 0x4552  # "ER": keeps the strategy's draws apart from the trainer's own ctx.generator uses


@dataclass(frozen=True)
class ExperienceReplayConfig(StrategyConfig):
    """Knobs of ``er``.

    Attributes:
        memory_frames: capacity of the reservoir memory (frames of earlier tasks).
        replay_fraction: share ``f`` of memory frames in each combined batch, ``0 <= f < 1``:
            a batch of ``B`` gets ``round(B·f/(1−f))`` memory frames (0.5: ``B`` of them).
    """

    memory_frames: int = 1000
    replay_fraction: float = 0.5

    def __post_init__(self) -> None:
        if int(self.memory_frames) < 0:
            raise ValueError(f"memory_frames must be >= 0, got {self.memory_frames}")
        if not 0.0 <= float(self.replay_fraction) < 1.0:
            raise ValueError(f"replay_fraction must be in [0, 1), got {self.replay_fraction}")


class ExperienceReplay(Strategy):
    """Reservoir replay over the stream (see the module docs).

    Attributes:
        memory: ``[n, 2]`` int64 ``(task index, row)`` of the frames held (``n <= memory_frames``).
    """

    name: ClassVar[str] = "er"
    config_class: ClassVar[type] = ExperienceReplayConfig
    cfg: ExperienceReplayConfig

    def __init__(self, cfg: ExperienceReplayConfig | None = None) -> None:
        super().__init__(cfg)
        self.memory = torch.zeros(0, 2, dtype=torch.long)
        self._priority = torch.zeros(0)
        self._seen = 0  # frames offered to the reservoir
        self._replayed = 0  # memory frames concatenated to batches, in total
        self._bytes_per_frame = 0
        self._done: list[int] = []  # task indices already offered to the memory
        self._abilities: list[str] = []  # stream index -> ability
        self._roots: dict[str, str | None] = {}  # ability -> TaskStorage directory, if any
        self._sources: dict[str, Any] = {}  # ability -> frame source (not in the state)

    # --- sources -------------------------------------------------------------------------------
    def attach(self, sources: Mapping[str, Any]) -> None:
        """Give the frame sources of already-learned abilities (after a checkpoint resume)."""
        self._sources.update(sources)

    def _register(self, ctx: TaskContext) -> None:
        abilities = [*ctx.history, ctx.ability]
        if self._abilities[: len(abilities)] != abilities[: len(self._abilities)]:
            raise ValueError(f"er: the stream changed: memory built on {self._abilities}, now {abilities}")
        if len(abilities) > len(self._abilities):
            self._abilities = abilities
        self._sources[ctx.ability] = ctx.data
        root = getattr(ctx.data, "root", None)
        self._roots[ctx.ability] = None if root is None else str(root)
        stream = ctx.state.get("stream") if isinstance(ctx.state, Mapping) else None
        if isinstance(stream, Mapping):
            for ability, source in stream.items():
                self._sources.setdefault(ability, source)

    def _source(self, task_index: int) -> Any:
        ability = self._abilities[task_index]
        if ability not in self._sources:
            root = self._roots.get(ability)
            if root is None or not Path(root).is_dir():
                raise RuntimeError(
                    f"er: the memory refers to frames of {ability!r} but its frame source is not "
                    "attached; after a resume call strategy.attach({ability: source}) or put the "
                    "sources in ctx.state['stream']"
                )
            from dell_rl.data.storage import TaskStorage

            self._sources[ability] = TaskStorage.open(root)
        return self._sources[ability]

    # --- hooks ---------------------------------------------------------------------------------
    def before_task(self, ctx: TaskContext) -> None:
        self._register(ctx)

    def after_task(self, ctx: TaskContext) -> None:
        self._register(ctx)
        if ctx.index in self._done:
            return  # already offered (a resumed run repeating the hook)
        n = len(ctx.data)
        if n and not self._bytes_per_frame:
            frame = ctx.data[torch.zeros(1, dtype=torch.long)]
            self._bytes_per_frame = int(frame.bytes())
        priority = torch.rand(n, generator=ctx.generator(_SALT))
        refs = torch.stack([torch.full((n,), ctx.index, dtype=torch.long), torch.arange(n)], 1)
        priority = torch.cat([self._priority, priority])
        refs = torch.cat([self.memory, refs])
        keep = min(self.cfg.memory_frames, len(priority))
        top = torch.topk(priority, keep, sorted=True).indices
        self._priority, self.memory = priority[top], refs[top]
        self._seen += n
        self._done.append(ctx.index)

    def replay_size(self, batch_size: int) -> int:
        """Memory frames added to a batch of ``batch_size`` current frames."""
        if not len(self.memory):
            return 0
        f = self.cfg.replay_fraction
        return int(round(batch_size * f / (1.0 - f)))

    def sample_memory(self, ctx: TaskContext, count: int, step: int) -> torch.Tensor:
        """``[count, 2]`` memory references for optimizer step ``step`` (without replacement
        while the step's draw fits in the memory). Under torchrun the step draws ``count`` per
        rank at once and rank ``r`` takes the ``r``-th ``count``: the ranks replay disjoint
        memory frames, as one process replaying ``count × ranks`` would."""
        g = ctx.generator(_SALT, step)
        n = len(self.memory)
        total = count * ctx.world_size
        if total <= n:
            pick = torch.randperm(n, generator=g)[:total]
        else:
            pick = torch.randint(n, (total,), generator=g)
        return self.memory[pick[ctx.rank * count:(ctx.rank + 1) * count]]

    def process_batch(self, ctx: TaskContext, batch: TensorDictBase, step: int) -> TensorDictBase:
        count = self.replay_size(batch.shape[0]) if batch.batch_dims == 1 else 0
        if count == 0:
            return batch
        self._register(ctx)  # a resumed run skips before_task: pick the sources up here
        refs = self.sample_memory(ctx, count, step)
        keys = list(batch.keys(include_nested=True, leaves_only=True))
        parts = []
        for task_index in refs[:, 0].unique(sorted=True).tolist():
            rows = refs[refs[:, 0] == task_index, 1]
            frames = self._source(task_index)[rows]
            missing = [k for k in keys if k not in frames.keys(include_nested=True, leaves_only=True)]
            if missing:
                raise KeyError(f"er: the memory frames of {self._abilities[task_index]!r} lack {missing}")
            parts.append(frames.select(*keys).to(batch.device))
        self._replayed += count * ctx.world_size  # every rank replays as many
        return torch.cat([batch, *parts], 0)

    # --- state and cost ------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "memory": self.memory.clone(),
            "priority": self._priority.clone(),
            "seen": self._seen,
            "replayed": self._replayed,
            "bytes_per_frame": self._bytes_per_frame,
            "done": list(self._done),
            "abilities": list(self._abilities),
            "roots": dict(self._roots),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.memory = state["memory"].clone().long()
        self._priority = state["priority"].clone()
        self._seen = int(state["seen"])
        self._replayed = int(state["replayed"])
        self._bytes_per_frame = int(state["bytes_per_frame"])
        self._done = [int(i) for i in state["done"]]
        self._abilities = list(state["abilities"])
        self._roots = dict(state["roots"])

    def cost(self) -> dict[str, Any]:
        """``extra_frames``: memory frames replayed in total; ``extra_memory_bytes``: what the
        held frames would take in RAM (held × bytes per frame, measured on one frame; the
        strategy itself keeps only references: ``reference_bytes``)."""
        return {
            "extra_frames": self._replayed,
            "extra_memory_bytes": len(self.memory) * self._bytes_per_frame,
            "memory_frames": len(self.memory),
            "memory_capacity": self.cfg.memory_frames,
            "frames_seen": self._seen,
            "reference_bytes": self.memory.numel() * self.memory.element_size()
            + self._priority.numel() * self._priority.element_size(),
        }
