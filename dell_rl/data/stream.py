"""The lifelong task stream: the task storages of a dataset directory, in the paper's order.

A dataset directory holds one task storage per ability (``<dir>/<ability>/``, see
:mod:`dell_rl.data.storage`). :class:`TaskStream` opens those present in the lifelong order of
:data:`~dell_rl.data.keys.ABILITIES`, gives a replay buffer over one task, and a
``ReplayBufferEnsemble`` over several: each sampled batch is split into ``num_buffer_sampled``
equal chunks, each chunk drawn from one task picked with probabilities ``p`` (default:
proportional to the tasks' frames), for sampling a stream by hand.

Any frame source (``len`` + ``[index_tensor]``: a task storage, :class:`ConcatFrames`,
:class:`FramePrefix`, a TensorDict) reads as a torchrl storage through :class:`FrameStorage`;
:func:`frames_buffer` puts a replay buffer on it, which is how the trainer draws its epochs:
one permutation of a task, of a DAgger aggregate or, for joint training, of the union of the
tasks (a :class:`ConcatFrames`). The trainer does not sample a mixture: an epoch is every frame
once, which the ensemble's fixed per-task chunks do not give, and experience replay puts a fixed
number of memory frames into every batch (:mod:`dell_rl.lifelong.er`).

Example:
    >>> from dell_rl.data.stream import TaskStream
    >>> stream = TaskStream("data/default")  # doctest: +SKIP
    >>> stream.abilities  # doctest: +SKIP
    ['EmgBrake', 'TSign', 'Merge', 'Overtake', 'GiveWay']
    >>> stream.buffer("Merge", batch_size=32).sample()["obs", "bev"].shape  # doctest: +SKIP
    torch.Size([32, 7, 64, 64])
    >>> stream.sample(64, abilities=["EmgBrake", "TSign"]).shape  # doctest: +SKIP
    torch.Size([64])
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.data import (
    ReplayBufferEnsemble,
    SamplerWithoutReplacement,
    Storage,
    TensorDictReplayBuffer,
)

from dell_rl.data.keys import ABILITIES, task_id
from dell_rl.data.storage import META_FILE, StorageError, TaskStorage

__all__ = ["ConcatFrames", "FramePrefix", "FrameRows", "FrameStorage", "FramesWith", "TaskStream", "frames_buffer"]


class TaskStream:
    """Task storages of ``root`` in lifelong order.

    Args:
        root: the dataset directory.
        abilities: the abilities to open (each must be present); default every ability present.
    """

    def __init__(self, root: str | os.PathLike, abilities: Sequence[str] | None = None):
        self.root = Path(root)
        if not self.root.is_dir():
            raise StorageError(f"dataset directory {self.root} does not exist; collect it with `dell collect --all`")
        if abilities is None:
            abilities = [a for a in ABILITIES if (self.root / a / META_FILE).exists()]
            if not abilities:
                raise StorageError(f"no task storage in {self.root}; collect one with `dell collect`")
        else:
            abilities = sorted(abilities, key=task_id)
        self.tasks: dict[str, TaskStorage] = {a: TaskStorage.open(self.root / a) for a in abilities}

    @property
    def abilities(self) -> list[str]:
        return list(self.tasks)

    def __len__(self) -> int:
        return len(self.tasks)

    def __iter__(self):
        return iter(self.tasks.items())

    def __getitem__(self, ability: str | int) -> TaskStorage:
        if isinstance(ability, int):
            return list(self.tasks.values())[ability]
        if ability not in self.tasks:
            raise KeyError(f"{ability!r} is not in the stream {self.root} (has {', '.join(self.tasks)})")
        return self.tasks[ability]

    def buffer(self, ability: str | int, batch_size: int | None = None, **kwargs) -> TensorDictReplayBuffer:
        """A replay buffer sampling one task's frames."""
        return self[ability].replay_buffer(batch_size=batch_size, **kwargs)

    def mixture(self, batch_size: int, abilities: Sequence[str] | None = None,
                p: Sequence[float] | None = None, num_buffer_sampled: int | None = None) -> ReplayBufferEnsemble:
        """A ``ReplayBufferEnsemble`` over ``abilities`` (default all); ``p`` defaults to the
        tasks' frame shares; ``batch_size`` must divide by ``num_buffer_sampled`` (default the
        number of tasks). Its samples have shape ``[num_buffer_sampled, batch_size / that]``."""
        abilities = list(abilities or self.tasks)
        k = num_buffer_sampled or len(abilities)
        if batch_size % k:
            raise ValueError(f"batch_size {batch_size} must divide by num_buffer_sampled {k}")
        if p is None:
            total = sum(len(self[a]) for a in abilities)
            p = [len(self[a]) / total for a in abilities]
        if len(p) != len(abilities):
            raise ValueError(f"p has {len(p)} entries for {len(abilities)} tasks")
        return ReplayBufferEnsemble(*(self.buffer(a) for a in abilities), p=list(p),
                                    batch_size=batch_size, num_buffer_sampled=k)

    def sample(self, batch_size: int, abilities: Sequence[str] | None = None,
               p: Sequence[float] | None = None) -> TensorDictBase:
        """One 1-D batch of ``batch_size`` frames from a mixture of tasks (see :meth:`mixture`)."""
        return self.mixture(batch_size, abilities, p).sample().reshape(-1)


class ConcatFrames:
    """Several frame sources read as one (joint training): ``len`` and ``[index_tensor]``.

    Index ``i`` maps to source ``k`` with ``offsets[k] <= i < offsets[k + 1]``; a batch keeps the
    order of its indices.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> a = TensorDict({"x": torch.arange(3)}, [3]); b = TensorDict({"x": torch.arange(10, 12)}, [2])
        >>> both = ConcatFrames([a, b])
        >>> len(both), both[torch.tensor([4, 0, 3])]["x"].tolist()
        (5, [11, 0, 10])
    """

    def __init__(self, sources: Sequence):
        if not sources:
            raise ValueError("ConcatFrames needs at least one frame source")
        self.sources = list(sources)
        self.offsets = [0]
        for s in self.sources:
            self.offsets.append(self.offsets[-1] + len(s))
        self._ends = torch.tensor(self.offsets[1:], dtype=torch.int64)

    def __len__(self) -> int:
        return self.offsets[-1]

    def __getitem__(self, index) -> TensorDictBase:
        index = torch.as_tensor(index, dtype=torch.int64).reshape(-1)
        if index.numel() and (index.min() < 0 or index.max() >= len(self)):
            raise IndexError(f"index out of range for {len(self)} frames")
        which = torch.bucketize(index, self._ends, right=True)
        parts, positions = [], []
        for k in which.unique().tolist():
            sel = (which == k).nonzero().reshape(-1)
            parts.append(self.sources[k][index[sel] - self.offsets[k]])
            positions.append(sel)
        out = torch.cat(parts) if len(parts) > 1 else parts[0]
        order = torch.cat(positions).argsort()
        return out[order]


class FramePrefix:
    """The first ``frames`` frames of a frame source (``len`` + ``[index_tensor]``), read in place.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> head = FramePrefix(TensorDict({"x": torch.arange(10)}, [10]), 4)
        >>> len(head), head[torch.tensor([3, 0])]["x"].tolist()
        (4, [3, 0])
    """

    def __init__(self, source, frames: int):
        if not 0 <= int(frames) <= len(source):
            raise ValueError(f"FramePrefix: {frames} frames asked of a source holding {len(source)}")
        self.source, self.frames = source, int(frames)

    def __len__(self) -> int:
        return self.frames

    def __getitem__(self, index) -> TensorDictBase:
        index = torch.as_tensor(index, dtype=torch.int64).reshape(-1)
        if index.numel() and (index.min() < 0 or index.max() >= self.frames):
            raise IndexError(f"index out of range for {self.frames} frames")
        return self.source[index]


class FrameRows:
    """The frames ``rows`` of a frame source (``len`` + ``[index_tensor]``), in that order:
    index ``i`` reads ``source[rows[i]]`` in place (one rank's shard of an epoch,
    :func:`dell_rl.trainers.distributed.epoch_shard`).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> some = FrameRows(TensorDict({"x": torch.arange(10, 20)}, [10]), torch.tensor([7, 2, 5]))
        >>> len(some), some[torch.tensor([2, 0])]["x"].tolist()
        (3, [15, 17])
    """

    def __init__(self, source, rows: torch.Tensor):
        rows = torch.as_tensor(rows, dtype=torch.int64).reshape(-1)
        if rows.numel() and (rows.min() < 0 or rows.max() >= len(source)):
            raise IndexError(f"FrameRows: rows out of range for a source of {len(source)} frames")
        self.source, self.rows = source, rows

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, index) -> TensorDictBase:
        return self.source[self.rows[torch.as_tensor(index, dtype=torch.int64).reshape(-1)]]


class FramesWith:
    """A frame source (``len`` + ``[index_tensor]``) with per-frame tensors of its own beside
    the source's keys: index ``i`` reads ``source[i]`` and row ``i`` of each column (a frozen
    perception's features, :class:`dell_rl.trainers.FrozenFeatures`).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> src = TensorDict({"x": torch.arange(4)}, [4])
        >>> both = FramesWith(src, {"y": torch.arange(40, 44)})
        >>> out = both[torch.tensor([3, 1])]
        >>> len(both), out["x"].tolist(), out["y"].tolist()
        (4, [3, 1], [43, 41])
    """

    def __init__(self, source, columns: dict) -> None:
        for key, col in columns.items():
            if len(col) != len(source):
                raise ValueError(f"FramesWith: column {key!r} has {len(col)} rows for {len(source)} frames")
        self.source, self.columns = source, dict(columns)

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, index) -> TensorDictBase:
        index = torch.as_tensor(index, dtype=torch.int64).reshape(-1)
        out = self.source[index]
        for key, col in self.columns.items():
            out.set(key, col[index])
        return out


class FrameStorage(Storage):
    """A frame source (``len`` + ``[index_tensor]``) as a read-only torchrl ``Storage``.

    ``get(index)`` is ``source[index]``, ``len`` is ``len(source)``: the frames stay where they
    are (a task storage's memmap files, the sources of a :class:`ConcatFrames`), so one replay
    buffer reads a task, a DAgger aggregate or the joint union alike, and only the committed
    rows of a task storage (its ``meta.json`` frames) are ever sampled. Writing raises.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> st = FrameStorage(TensorDict({"x": torch.arange(5)}, [5]))
        >>> len(st), st.get(torch.tensor([4, 1]))["x"].tolist()
        (5, [4, 1])
    """

    def __init__(self, source) -> None:
        super().__init__(max_size=len(source))
        self.source = source

    def __len__(self) -> int:
        return len(self.source)

    def get(self, index) -> TensorDictBase:
        return self.source[index]

    def set(self, cursor, data, *, set_cursor: bool = True):
        raise RuntimeError("FrameStorage is read-only: write frames to their task storage")

    def contains(self, item) -> bool:
        return 0 <= int(item) < len(self)

    def state_dict(self) -> dict:
        return {}  # nothing of its own: the frames belong to the source

    def load_state_dict(self, state_dict: dict) -> None:
        pass

    def _empty(self) -> None:
        raise RuntimeError("FrameStorage is read-only: it cannot be emptied")


def frames_buffer(source, batch_size: int, *, generator: torch.Generator | None = None,
                  prefetch: int | None = None, sampler=None) -> TensorDictReplayBuffer:
    """A ``TensorDictReplayBuffer`` over the frame source ``source`` (:class:`FrameStorage`).

    The default sampler is ``SamplerWithoutReplacement(drop_last=False)``: successive samples
    walk one permutation of the frames, drawn with ``torch.randperm(len(source),
    generator=generator)``, so a buffer built with a seeded generator gives the same batches
    every run. ``prefetch`` batches are gathered ahead on a worker thread (torchrl's
    ``prefetch``); with one worker they come out in the sampler's order.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> data = TensorDict({"x": torch.arange(5)}, [5])
        >>> rb = frames_buffer(data, 2, generator=torch.Generator().manual_seed(0))
        >>> [rb.sample()["x"].tolist() for _ in range(3)]
        [[4, 0], [1, 3], [2]]
        >>> torch.randperm(5, generator=torch.Generator().manual_seed(0)).tolist()
        [4, 0, 1, 3, 2]
    """
    return TensorDictReplayBuffer(
        storage=FrameStorage(source), batch_size=batch_size, generator=generator, prefetch=prefetch,
        sampler=SamplerWithoutReplacement(drop_last=False) if sampler is None else sampler,
        collate_fn=_as_sampled,
    )


def _as_sampled(batch: TensorDictBase) -> TensorDictBase:
    """The collate function of a :class:`FrameStorage` buffer: ``get`` returns the batch whole."""
    return batch
