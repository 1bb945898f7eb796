"""Trainer batch speed: the torchrl replay-buffer path against the index path it replaced.

One run, one task storage on disk, the same model and the same batches for both paths:

* **replay**: :class:`~dell_rl.trainers.trainer.ReplayBatches`, the trainer's default (a
  ``TensorDictReplayBuffer`` over the task's frames, ``SamplerWithoutReplacement`` seeded per
  epoch, torchrl's ``prefetch`` gathering the next batch while the step runs);
* **index**: :class:`~dell_rl.trainers.trainer.IndexBatches`, the seeded ``randperm`` cut into
  index batches, ``data[index]`` on a worker thread (the trainer's loop before issue 16).

Two measurements, each alternating the paths round after round so that a change of machine
load hits both alike:

1. **train**: ``LifelongTrainer.train_task`` on the ``--config``'s model (as a baseline: DeLL's
   DPMM refits between epochs would blur the epoch times), one stage of ``--epochs`` epochs;
   samples/s of every epoch, timed between the strategy hooks that surround it;
2. **load**: the batch source alone, iterated without a model (what the path itself costs).

Each is reported per wall-clock second and per CPU second of the process (all its threads:
``time.process_time``); on a machine other jobs load, the CPU figure is the steadier one. It
prints the median samples/s of each path and the ratios replay / index (>= 0.9 keeps the
replay path, issue 16). The data is a synthetic task storage of ``--frames`` frames with the
config's observation shapes, or the first ``--frames`` frames of a collected one (``--data``).

Usage::

    python benchmarks/batches.py                                   # synthetic, 1024 frames
    python benchmarks/batches.py --data data/cpu/GiveWay --frames 4096 --json runs/bench_batches.json
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from dell_rl.data import keys
from dell_rl.data.atomic import write_json_atomic
from dell_rl.data.storage import TaskStorage
from dell_rl.data.stream import FramePrefix
from dell_rl.lifelong import Stage, Strategy
from dell_rl.modules import make_model
from dell_rl.study.config import load_config
from dell_rl.trainers import LifelongTrainer, make_loss
from dell_rl.trainers.trainer import IndexBatches, ReplayBatches

PATHS = {"replay": ReplayBatches, "index": IndexBatches}


def synthetic_storage(root: Path, frames: int, spec: keys.ObservationSpec) -> TaskStorage:
    """A task storage of ``frames`` random frames with every key the losses read, stored with
    the contract's dtypes (uint8 BEV rasters), in episodes of 200 frames."""
    g = torch.Generator().manual_seed(0)
    td = TensorDict({}, batch_size=[frames])
    for key, shape in spec.shapes().items():
        dtype = torch.from_numpy(np.empty(0, dtype=spec.dtypes()[key])).dtype
        value = torch.rand(frames, *shape, generator=g)
        td.set(key, (value * 5).to(dtype) if not dtype.is_floating_point else value)
    td.set(keys.EXPERT_WAYPOINTS, torch.cumsum(td.get(keys.EXPERT_WAYPOINTS), 1))
    td.set(keys.EXPERT_TARGET_SPEED, 30.0 * td.get(keys.EXPERT_TARGET_SPEED))
    td.set(keys.TASK, torch.zeros(frames, dtype=torch.long))
    lengths = [min(200, frames - s) for s in range(0, frames, 200)]
    td.set(keys.EPISODE, torch.repeat_interleave(torch.arange(len(lengths)), torch.tensor(lengths)))
    st = TaskStorage.create(root, "EmgBrake", capacity=frames)
    st.append(td, episodes=[(e, e, n) for e, n in enumerate(lengths)])
    return TaskStorage.open(root)


def task_data(data: Path | None, frames: int, spec: keys.ObservationSpec, tmp: Path):
    """The benchmark's task: the first ``frames`` frames of the storage ``data``, or a
    :func:`synthetic_storage` of ``frames`` frames under ``tmp`` when ``data`` is None."""
    if data is None:
        return synthetic_storage(tmp / "EmgBrake", frames, spec)
    st = TaskStorage.open(data)
    return FramePrefix(st, min(frames, len(st)))


class Clock:
    """Wall and process-CPU seconds since it was (re)started."""

    def __init__(self) -> None:
        self.restart()

    def restart(self) -> None:
        self.wall, self.cpu = time.perf_counter(), time.process_time()

    def rates(self, frames: int) -> dict[str, float]:
        """``frames`` per wall second and per CPU second since the start."""
        return {"wall": frames / (time.perf_counter() - self.wall),
                "cpu": frames / max(time.process_time() - self.cpu, 1e-9)}


class EpochTimer(Strategy):
    """One stage of ``epochs`` epochs; records each epoch's samples/s (:meth:`Clock.rates`)."""

    def __init__(self, epochs: int) -> None:
        super().__init__()
        self.epochs, self.rows, self.clock, self._frames = epochs, [], Clock(), 0

    def plan_task(self, ctx, stages):
        return [Stage("main", self.epochs)]

    def before_stage(self, ctx, stage):
        self.clock.restart()

    def process_batch(self, ctx, batch, step):
        self._frames += batch.shape[0]
        return batch

    def after_epoch(self, ctx, stage, epoch):
        self.rows.append(self.clock.rates(self._frames))
        self.clock.restart()
        self._frames = 0


def train_rates(path: str, data, cfg, args) -> list[dict[str, float]]:
    """samples/s of each epoch of one ``train_task`` on ``data`` with the ``path`` batches."""
    model_cfg = cfg.model.replace(architecture="baseline")
    torch.manual_seed(0)
    timer = EpochTimer(args.epochs)
    train = dataclasses.replace(cfg.train, batch_size=args.batch_size, threads=args.threads, logger="none",
                                epochs_aux=0)
    trainer = LifelongTrainer(make_model(model_cfg, cfg.data.observation), timer, train, progress=False,
                              batches=PATHS[path])
    trainer.train_task(0, "EmgBrake", data, [])
    return timer.rows


def load_rate(path: str, data, wanted: list, args, seed: int) -> dict[str, float]:
    """samples/s of one epoch of the ``path`` batch source alone."""
    clock = Clock()
    batches = PATHS[path](data, args.batch_size, torch.Generator().manual_seed(seed), wanted)
    frames = 0
    try:
        for batch in batches:
            frames += batch.shape[0]
    finally:
        batches.close()
    return clock.rates(frames)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", default="cpu", help="study config whose model and observation to use")
    p.add_argument("--data", type=Path, help="a collected task storage (default: a synthetic one)")
    p.add_argument("--frames", type=int, default=1024, help="frames of the task (a prefix of --data)")
    p.add_argument("--batch-size", type=int, default=None, help="default: the config's train.batch_size")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (stable numbers)")
    p.add_argument("--epochs", type=int, default=1, help="epochs per train_task")
    p.add_argument("--rounds", type=int, default=4, help="train rounds per path (alternating)")
    p.add_argument("--load-rounds", type=int, default=5, help="load-only epochs per path (alternating)")
    p.add_argument("--json", type=Path, help="where to write the results")
    args = p.parse_args(argv)
    cfg = load_config(args.config)
    args.batch_size = args.batch_size or cfg.train.batch_size
    torch.set_num_threads(args.threads)
    tmp = Path(tempfile.mkdtemp(prefix="bench_batches_"))
    try:
        data = task_data(args.data, args.frames, cfg.data.observation, tmp)
        wanted = list(dict.fromkeys([*make_loss(make_model(cfg.model.replace(architecture="baseline"),
                                                          cfg.data.observation)).in_keys, keys.TASK]))
        train = {k: [] for k in PATHS}
        load = {k: [] for k in PATHS}
        for r in range(args.load_rounds):
            for path in PATHS:
                load[path].append(load_rate(path, data, wanted, args, seed=r))
        for path in PATHS:  # warm-up: first steps allocate, first reads fault pages in
            train_rates(path, FramePrefix(data, min(len(data), 4 * args.batch_size)), cfg, args)
        for r in range(args.rounds):
            for path in PATHS:
                train[path] += train_rates(path, data, cfg, args)
                print(f"  round {r + 1}/{args.rounds} {path}: {train[path][-1]['wall']:.0f} samples/s",
                      file=sys.stderr, flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    rows = {path: {f"{what}_samples_per_{clock}": round(statistics.median(r[clock] for r in runs[path]), 1)
                   for what, runs in (("train", train), ("load", load)) for clock in ("wall", "cpu")}
            for path in PATHS}
    for path in PATHS:
        rows[path].update(train_epochs=train[path], load_epochs=load[path])
    names = [f"{w}_samples_per_{c}" for w in ("train", "load") for c in ("wall", "cpu")]
    ratio = {m: round(rows["replay"][m] / rows["index"][m], 3) for m in names}
    print(f"{len(data)} frames, batch {args.batch_size}, {args.threads} thread(s), config {args.config} "
          f"({'synthetic' if args.data is None else args.data}); median samples/s")
    print(f"{'path':<8}" + "".join(f"{n.replace('_samples_per_', ' /'):>14}" for n in names))
    for path in (*PATHS, "ratio"):
        values = ratio if path == "ratio" else rows[path]
        print(f"{path:<8}" + "".join(f"{values[n]:>14.3f}" if path == "ratio" else f"{values[n]:>14.1f}"
                                     for n in names))
    ok = "ok" if min(ratio["train_samples_per_wall"], ratio["train_samples_per_cpu"]) >= 0.9 else "SLOWER than 0.9x"
    print(f"replay / index, training: {ratio['train_samples_per_wall']:.3f}x per wall second, "
          f"{ratio['train_samples_per_cpu']:.3f}x per CPU second ({ok})")
    if args.json is not None:
        result = {"rows": rows, "ratio_replay_over_index": ratio,
                  "setup": {"frames": len(data), "batch_size": args.batch_size, "threads": args.threads,
                            "config": args.config, "data": None if args.data is None else str(args.data),
                            "epochs": args.epochs, "rounds": args.rounds, "torch": torch.__version__,
                            "platform": platform.platform()}}
        write_json_atomic(args.json, result)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
