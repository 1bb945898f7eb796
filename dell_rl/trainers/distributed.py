"""Data-parallel training under ``torchrun``: which process this is, and the few collectives the
trainer and the study need.

``torchrun --nproc_per_node N -m dell_rl.cli lifelong ...`` starts ``N`` copies of the command
with ``WORLD_SIZE``, ``RANK`` and ``LOCAL_RANK`` in their environment. :func:`current_world`
reads them and, when ``WORLD_SIZE > 1``, joins the process group (``gloo`` on the CPU,
``cpu:gloo,cuda:nccl`` when training runs on CUDA, each rank on ``cuda:LOCAL_RANK``). Without
them it returns the one-process :class:`World`, whose collectives do nothing: a run outside
torchrun gives, bit for bit, what it gave before this module existed (the resume tests pin it).

What each piece does under ``N`` ranks (the trainer, :mod:`dell_rl.trainers.refit` and
:mod:`dell_rl.study.protocol` call them):

* **batches** — :func:`epoch_shard`: every rank draws the *same* seeded permutation of the
  epoch, cut into global batches of ``train.batch_size`` frames as one process cuts it; rank
  ``r`` takes the ``r``-th slice of ``batch_size / N`` frames of each. The ranks' shards are
  disjoint, and step ``k`` of an ``N``-rank run sees the frames of step ``k`` of a 1-rank run
  (every full batch).
  The last, short global batch of ``rest`` frames is split the same way, ``rest // N`` frames
  per rank, when each rank gets at least 2 (batch norm); its last ``rest % N`` frames (all
  ``rest`` when ``rest < 2N``) are not seen in that epoch (another permutation next epoch).
  Every rank thus takes the same number of steps of the same size: no rank waits in an
  all-reduce for a batch that never comes, and the mean of the ranks' mean losses is the mean
  loss of the global batch.
* **gradients** — :meth:`World.wrap` puts ``DistributedDataParallel`` around the module whose
  forward computes the losses and the strategy's penalty (no buffer sync before each
  forward, see below).
* **batch norm** — no ``SyncBatchNorm``: each rank normalises its own ``batch_size / N`` frames
  (DDP's default). ``SyncBatchNorm`` refuses CPU modules ("SyncBatchNorm layers only work with
  GPU modules", torch 2.13), so the CPU path could not use it, and one behaviour on every
  device keeps runs comparable; it only matters for task 1 (later tasks run the backbone
  frozen, in eval mode). The running statistics, which every rank updates from its own
  frames, are averaged over the ranks after every epoch (:meth:`World.average_batch_norm`), so
  evaluation, the refits and the checkpoint see the same statistics on every rank (and the
  average describes the whole epoch, not rank 0's shard).
* **refits, evaluation, writes** — rank 0 fits the DPMMs (on fused features the ranks compute
  for a slice of the frames each, :meth:`World.gather`) and broadcasts the knowledge spaces
  (:meth:`World.broadcast_module`); rank 0 alone evaluates, collects DAgger rounds and writes
  checkpoints, logs and results while the others wait at a :meth:`World.barrier` (for up to
  :data:`TIMEOUT`).
* **state** — a checkpoint of an ``N``-rank run records ``N`` and every rank's torch RNG state,
  so a resumed run (started with the same ``N``) continues each rank where it was.

Example (one process, as outside torchrun):
    >>> import torch
    >>> from dell_rl.trainers.distributed import World, current_world, epoch_shard
    >>> world = current_world()
    >>> world.size, world.rank, world.main
    (1, 0, True)
    >>> g = lambda: torch.Generator().manual_seed(0)
    >>> torch.randperm(10, generator=g()).tolist()
    [4, 1, 7, 5, 3, 9, 0, 8, 6, 2]
    >>> [epoch_shard(10, 4, g(), World(rank=r, size=2))[0].tolist() for r in (0, 1)]
    [[4, 1, 3, 9], [7, 5, 0, 8]]

Runnable under torchrun (two ranks on one machine, the gloo backend)::

    torchrun --nproc_per_node 2 -m dell_rl.trainers.distributed

prints each rank's shard of a 10-frame epoch, and the rank-0 value every rank received.
"""

from __future__ import annotations

import atexit
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import torch
from torch import nn
from torch.utils._pytree import tree_map

__all__ = ["ONE_PROCESS", "TIMEOUT", "World", "current_world", "epoch_shard"]

#: how long a rank waits in a collective: the others wait at a barrier while rank 0 evaluates
#: every ability closed loop or collects a DAgger round (hours at the paper's scale), far past
#: torch's default of 30 minutes; a rank that dies ends the job at once anyway (torchrun stops
#: the others)
TIMEOUT = timedelta(hours=12)


@dataclass(frozen=True)
class World:
    """This process's place among the ranks of a run (one process: ``rank 0 of 1``).

    Every collective is a no-op for a one-process world and returns its input, so callers
    call them unconditionally.
    """

    rank: int = 0
    size: int = 1
    local_rank: int = 0

    def __post_init__(self) -> None:
        if self.size < 1 or not 0 <= self.rank < self.size or self.local_rank < 0:
            raise ValueError(f"not a place in a world: rank {self.rank} of {self.size} "
                             f"(local rank {self.local_rank})")

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None) -> World:
        """The world torchrun describes in ``WORLD_SIZE``, ``RANK`` and ``LOCAL_RANK``
        (absent: one process)."""
        env = os.environ if env is None else env
        try:
            size = int(env.get("WORLD_SIZE", "1"))
            rank = int(env.get("RANK", "0"))
            local = int(env.get("LOCAL_RANK", str(rank)))
        except ValueError:
            raise ValueError(
                f"WORLD_SIZE={env.get('WORLD_SIZE')!r}, RANK={env.get('RANK')!r}, LOCAL_RANK="
                f"{env.get('LOCAL_RANK')!r}: torchrun sets integers; start the run with torchrun "
                "or unset them"
            ) from None
        return cls(rank=rank, size=size, local_rank=local)

    @property
    def main(self) -> bool:
        """Rank 0: the rank that refits, evaluates and writes."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.size > 1

    def __str__(self) -> str:
        return f"rank {self.rank} of {self.size}"

    # --- checks ------------------------------------------------------------------------------
    def rank_batch(self, batch_size: int) -> int:
        """Frames per rank of a global batch of ``batch_size``; refuses a world size that does
        not divide it."""
        if batch_size % self.size:
            raise ValueError(
                f"train.batch_size={batch_size} does not divide among {self.size} ranks "
                f"(torchrun --nproc_per_node {self.size}): each rank trains on batch_size / ranks "
                f"frames; set train.batch_size to a multiple of {self.size} (--set "
                f"train.batch_size={max(self.size, batch_size // self.size * self.size)}) or change "
                "--nproc_per_node"
            )
        return batch_size // self.size

    def device(self, device: torch.device) -> torch.device:
        """``device`` for this rank: a CUDA device becomes ``cuda:LOCAL_RANK`` under torchrun."""
        if self.distributed and device.type == "cuda":
            device = torch.device("cuda", self.local_rank)
            torch.cuda.set_device(device)
        return device

    # --- collectives -------------------------------------------------------------------------
    def barrier(self) -> None:
        """Wait until every rank gets here."""
        if self.distributed:
            torch.distributed.barrier()

    def broadcast(self, obj: Any) -> Any:
        """Rank 0's ``obj`` on every rank (tensors in it travel on the CPU)."""
        if not self.distributed:
            return obj
        box = [_to_cpu(obj) if self.main else None]
        torch.distributed.broadcast_object_list(box, src=0)
        return box[0]

    def gather(self, obj: Any) -> list[Any] | None:
        """Every rank's ``obj``, in rank order, on rank 0 (None on the others)."""
        if not self.distributed:
            return [obj]
        out = [None] * self.size if self.main else None
        torch.distributed.gather_object(_to_cpu(obj), out, dst=0)
        return out

    def split(self, items: torch.Tensor) -> torch.Tensor:
        """This rank's contiguous part of ``items`` (``ceil(len / size)`` each; the last ranks
        may get fewer or none); :meth:`gather` of the parts restores the order."""
        if not self.distributed:
            return items
        chunk = -(-len(items) // self.size)
        return items[self.rank * chunk:(self.rank + 1) * chunk]

    def broadcast_module(self, module: nn.Module) -> None:
        """Give every rank rank 0's state of ``module`` (parameters, buffers, extra state:
        a knowledge space with its DPMM)."""
        if self.distributed:
            state = self.broadcast(module.state_dict() if self.main else None)
            if not self.main:
                module.load_state_dict(state)

    @torch.no_grad()
    def average_(self, tensors: Iterable[torch.Tensor]) -> None:
        """Replace each floating-point tensor by its mean over the ranks (the same on every rank)."""
        if not self.distributed:
            return
        for t in tensors:
            if t.is_floating_point():
                torch.distributed.all_reduce(t, op=torch.distributed.ReduceOp.SUM)
                t.div_(self.size)

    def average_batch_norm(self, model: nn.Module) -> None:
        """Average the running statistics of the batch-norm layers that trained (train mode)."""
        if self.distributed:
            self.average_(t for m in model.modules()
                          if isinstance(m, nn.modules.batchnorm._BatchNorm) and m.training
                          and m.track_running_stats for t in (m.running_mean, m.running_var))

    def wrap(self, module: nn.Module, find_unused_parameters: bool = True) -> nn.Module:
        """``DistributedDataParallel(module)`` under torchrun, ``module`` itself otherwise.

        Built for one epoch (the trainable set and the anchor tables change between epochs).
        ``find_unused_parameters``: some trainable parameters get no gradient (DDP then walks
        the graph every step to find them). Buffers are not broadcast before every forward
        (``forward_sync_buffers=False``, ``broadcast_buffers=False`` before torch 2.13):
        batch-norm statistics are averaged after the epoch, anchor tables broadcast after each
        refit, so they are the same on every rank when DDP syncs them at construction.
        """
        if not self.distributed:
            return module
        import inspect

        from torch.nn.parallel import DistributedDataParallel

        new = "forward_sync_buffers" in inspect.signature(DistributedDataParallel).parameters
        no_sync = {"forward_sync_buffers" if new else "broadcast_buffers": False}
        return DistributedDataParallel(module, find_unused_parameters=find_unused_parameters, **no_sync)


#: the world of a run outside torchrun (the default of every ``world`` argument)
ONE_PROCESS = World()


def _to_cpu(obj: Any) -> Any:
    return tree_map(lambda x: x.detach().cpu() if isinstance(x, torch.Tensor) else x, obj)


def epoch_shard(n: int, batch_size: int, generator: torch.Generator,
                world: World = ONE_PROCESS) -> tuple[torch.Tensor, int, int]:
    """``(rows, rank_batch, batches)`` of one epoch over ``n`` frames for ``world``'s rank: the
    rows it trains on in step order, frames per step, steps (the module docstring's
    sharding). One process: the permutation's frames, ``batch_size``, and the batches the
    trainer always took (a last batch of 2 or more frames kept).

    Example:
        >>> import torch
        >>> g = lambda: torch.Generator().manual_seed(0)  # permutation [4, 1, 7, 5, 3, 9, 0, 8, 6, 2]
        >>> rows, per_rank, steps = epoch_shard(10, 4, g(), World(rank=1, size=2))
        >>> rows.tolist(), per_rank, steps  # frames 6, 2 (the short last batch) are split 1 + 1: dropped
        ([7, 5, 0, 8], 2, 2)
        >>> epoch_shard(10, 4, g())[0].tolist(), epoch_shard(10, 4, g())[2]
        ([4, 1, 7, 5, 3, 9, 0, 8, 6, 2], 3)
    """
    per_rank = world.rank_batch(batch_size)
    perm = torch.randperm(n, generator=generator)
    full, rest = divmod(n, batch_size)
    last = rest // world.size if rest >= 2 * world.size else 0
    if not world.distributed:
        return perm[:full * batch_size + last], batch_size, full + bool(last)
    lo, hi = world.rank * per_rank, (world.rank + 1) * per_rank
    pieces = [perm[b * batch_size + lo:b * batch_size + hi] for b in range(full)]
    if last:
        start = full * batch_size + world.rank * last
        pieces.append(perm[start:start + last])
    rows = torch.cat(pieces) if pieces else perm[:0]
    return rows, per_rank, full + bool(last)


_JOINED: World | None = None


def current_world(device: torch.device | str | None = None) -> World:
    """This process's :class:`World`; under torchrun (``WORLD_SIZE > 1``) the first call joins
    the process group: ``gloo``, or ``cpu:gloo,cuda:nccl`` when ``device`` is CUDA (a later
    call's ``device`` does not change it).

    Raises:
        RuntimeError: torchrun asked for several ranks but this torch has no distributed
            support (or no gloo).
    """
    global _JOINED
    world = World.from_env()
    if not world.distributed:
        return world
    dist = torch.distributed
    if not dist.is_available() or not dist.is_gloo_available():
        raise RuntimeError(
            f"torchrun started {world.size} ranks, but this torch build has no torch.distributed "
            "gloo backend; install a torch with distributed support, or run one process (no torchrun)"
        )
    if not dist.is_initialized():
        name = "cpu" if device is None else str(device)  # a torch.device, or train.device's "auto"
        cuda = name.startswith("cuda") or (name == "auto" and torch.cuda.is_available())
        dist.init_process_group("cpu:gloo,cuda:nccl" if cuda else "gloo", timeout=TIMEOUT)
        atexit.register(_leave)
    if _JOINED is not None and _JOINED != world:
        raise RuntimeError(f"the torchrun environment changed from {_JOINED} to {world} in one process")
    _JOINED = world
    return world


def _leave() -> None:
    if torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()


def _demo() -> None:
    """``torchrun --nproc_per_node 2 -m dell_rl.trainers.distributed``."""
    world = current_world()
    rows, per_rank, steps = epoch_shard(10, 4, torch.Generator().manual_seed(0), world)
    value = world.broadcast({"from": world.rank, "x": torch.tensor([world.rank + 1.0])})
    t = torch.tensor([float(world.rank)])
    world.average_([t])
    print(f"{world}: rows {rows.tolist()} ({steps} steps of {per_rank}), broadcast {value}, "
          f"mean rank {t.item()}", flush=True)
    world.barrier()


if __name__ == "__main__":
    _demo()
