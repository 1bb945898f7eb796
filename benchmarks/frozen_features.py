"""Frozen-backbone training speed: the fused features computed once per stage against every step.

Tasks 2..N of the lifelong protocol train the planning part on a frozen perception.
``train.frozen_features`` (:class:`~dell_rl.trainers.FrozenFeatures`) perceives the task's frames
once per stage and the steps plan from that table; without it every step runs the perception
again. One run, one task storage on disk, the same model, seed and batches for both:

* **table**: ``train.frozen_features: true`` (the default);
* **every step**: ``train.frozen_features: false``.

Each is one ``LifelongTrainer.train_task`` of a later task (task index 1: one main stage,
backbone frozen) of ``--epochs`` epochs on the ``--config``'s model, ``--arch`` baseline or DeLL,
alternating the two round after round so that a change of machine load hits both alike. The
stage's samples/s counts everything from the stage's start to its last epoch's end: the
table's perception pass, and DeLL's knowledge-space refits (the same in both). It prints the
median samples/s of each and the ratio table / every step, and the largest difference of the
trained weights (float rounding: the perception is not batch-invariant to the bit).

Usage::

    python benchmarks/frozen_features.py                                # cpu config, synthetic, 2048 frames
    python benchmarks/frozen_features.py --arch dell --data data/demo/Merge --frames 4096 --json runs/bench_frozen.json
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from batches import Clock, task_data  # noqa: E402  (the sibling benchmark's helpers)

from dell_rl.data.atomic import write_json_atomic  # noqa: E402
from dell_rl.data.stream import FramePrefix  # noqa: E402
from dell_rl.lifelong import Stage, Strategy  # noqa: E402
from dell_rl.modules import make_model  # noqa: E402
from dell_rl.study.config import load_config  # noqa: E402
from dell_rl.trainers import LifelongTrainer  # noqa: E402

PATHS = {"table": True, "every step": False}


class FrozenStageTimer(Strategy):
    """One frozen-backbone stage of ``epochs`` epochs; records its frames and clock."""

    def __init__(self, epochs: int) -> None:
        super().__init__()
        self.epochs, self.frames, self.clock = epochs, 0, Clock()

    def plan_task(self, ctx, stages):
        return [Stage("main", self.epochs, train_backbone=False)]

    def before_stage(self, ctx, stage):
        self.clock.restart()

    def process_batch(self, ctx, batch, step):
        self.frames += batch.shape[0]
        return batch

    def after_epoch(self, ctx, stage, epoch):
        if epoch + 1 == self.epochs:
            self.rate = self.clock.rates(self.frames)


def frozen_stage(table: bool, data, cfg, args) -> tuple[dict[str, float], list[torch.Tensor]]:
    """samples/s of one frozen-backbone stage on ``data``, and the weights it ends with."""
    torch.manual_seed(0)
    timer = FrozenStageTimer(args.epochs)
    train = dataclasses.replace(cfg.train, batch_size=args.batch_size, threads=args.threads, logger="none",
                                frozen_features=table)
    model = make_model(cfg.model.replace(architecture=args.arch), cfg.data.observation)
    trainer = LifelongTrainer(model, timer, train, progress=False)
    trainer.train_task(1, "EmgBrake", data, ["TSign"])
    return timer.rate, [p.detach().clone() for p in model.parameters()]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", default="cpu", help="study config whose model and observation to use")
    p.add_argument("--arch", default="baseline", choices=["baseline", "dell"])
    p.add_argument("--data", type=Path, help="a collected task storage (default: a synthetic one)")
    p.add_argument("--frames", type=int, default=2048, help="frames of the task (a prefix of --data)")
    p.add_argument("--batch-size", type=int, default=None, help="default: the config's train.batch_size")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (stable numbers)")
    p.add_argument("--epochs", type=int, default=3, help="epochs of the frozen stage")
    p.add_argument("--rounds", type=int, default=3, help="stages per path (alternating)")
    p.add_argument("--json", type=Path, help="where to write the results")
    args = p.parse_args(argv)
    cfg = load_config(args.config)
    args.batch_size = args.batch_size or cfg.train.batch_size
    torch.set_num_threads(args.threads)
    tmp = Path(tempfile.mkdtemp(prefix="bench_frozen_"))
    runs = {k: [] for k in PATHS}
    weights = {}
    try:
        data = task_data(args.data, args.frames, cfg.data.observation, tmp)
        for table in PATHS.values():  # warm-up: first steps allocate, first reads fault pages in
            frozen_stage(table, FramePrefix(data, min(len(data), 4 * args.batch_size)), cfg, args)
        for r in range(args.rounds):
            for path, table in PATHS.items():
                rate, weights[path] = frozen_stage(table, data, cfg, args)
                runs[path].append(rate)
                print(f"  round {r + 1}/{args.rounds} {path}: {rate['wall']:.0f} samples/s",
                      file=sys.stderr, flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    rows = {path: {f"samples_per_{clock}": round(statistics.median(r[clock] for r in runs[path]), 1)
                   for clock in ("wall", "cpu")} for path in PATHS}
    ratio = {m: round(rows["table"][m] / rows["every step"][m], 3) for m in ("samples_per_wall", "samples_per_cpu")}
    diff = max(float((a - b).abs().max()) for a, b in zip(weights["table"], weights["every step"], strict=True))
    print(f"{len(data)} frames, {args.arch} on config {args.config}, batch {args.batch_size}, {args.threads} "
          f"thread(s), {args.epochs} epochs a stage ({'synthetic' if args.data is None else args.data})")
    print(f"{'':<12}{'samples/s':>12}{'per CPU s':>12}")
    for path in PATHS:
        print(f"{path:<12}{rows[path]['samples_per_wall']:>12.1f}{rows[path]['samples_per_cpu']:>12.1f}")
    print(f"table / every step: {ratio['samples_per_wall']:.3f}x per wall second, "
          f"{ratio['samples_per_cpu']:.3f}x per CPU second; largest weight difference {diff:.2e}")
    if args.json is not None:
        result = {"rows": rows, "ratio_table_over_every_step": ratio, "max_weight_difference": diff,
                  "stages": runs,
                  "setup": {"frames": len(data), "arch": args.arch, "batch_size": args.batch_size,
                            "threads": args.threads, "config": args.config, "epochs": args.epochs,
                            "rounds": args.rounds, "data": None if args.data is None else str(args.data),
                            "torch": torch.__version__, "platform": platform.platform()}}
        write_json_atomic(args.json, result)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
