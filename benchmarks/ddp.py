"""Data-parallel training speed: 1 rank against N ranks under torchrun, one CPU thread each.

One run of this script measures both, on the same synthetic task storage (``--frames`` frames
with the ``--config``'s observation shapes, the one ``benchmarks/batches.py`` builds) and the
same model (the config's, as a baseline: DeLL's DPMM refits run on rank 0 alone, see below):

* it starts ``python -m torch.distributed.run --standalone --nproc_per_node R`` for each ``R``
  of ``--ranks`` (default 1 and 2), ``--rounds`` times, alternating, so that a change of the
  machine's load hits every world size alike;
* every rank runs :class:`~dell_rl.trainers.LifelongTrainer` (``torch.set_num_threads(1)``,
  ``train.threads: 1``): one stage of ``--epochs`` epochs over the storage at the config's
  global ``train.batch_size`` (each of ``R`` ranks steps on ``batch_size / R`` frames, gradients
  all-reduced by ``DistributedDataParallel`` over gloo), epochs timed between the strategy hooks
  that surround them (``benchmarks/batches.py``'s ``EpochTimer``), the first epoch a warm-up;
* it prints the median training samples/s of each world size (all ranks' frames per wall
  second) and the ratio of each to 1 rank. Issue 15 asks >= 1.6x for 2 ranks on a CPU.

What does not scale: the DPMM refits (rank 0 fits while the others wait; the fused-feature pass
before each refit is split among the ranks), rank 0's closed-loop evaluations and DAgger rounds.
This benchmark times the SGD epochs only. It needs as many idle cores as ranks: on a machine
other jobs load, the ratio measures the load, not the scaling.

Usage::

    python benchmarks/ddp.py                                   # default config, 1 vs 2 ranks
    python benchmarks/ddp.py --config tiny --frames 512 --epochs 2 --rounds 1
    python benchmarks/ddp.py --ranks 1,2,4 --json runs/bench_ddp.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from batches import EpochTimer, synthetic_storage  # noqa: E402  (the sibling benchmark's helpers)

from dell_rl.data.atomic import write_json_atomic  # noqa: E402
from dell_rl.data.storage import TaskStorage  # noqa: E402
from dell_rl.modules import make_model  # noqa: E402
from dell_rl.study.config import load_config  # noqa: E402
from dell_rl.trainers import LifelongTrainer, current_world  # noqa: E402


def worker(args) -> None:
    """One rank (under torchrun): train one stage, rank 0 writes the epochs' global samples/s."""
    torch.set_num_threads(1)
    cfg = load_config(args.config)
    world = current_world("cpu")
    train = dataclasses.replace(cfg.train, threads=1, logger="none", epochs_aux=0, device="cpu")
    torch.manual_seed(0)
    model = make_model(cfg.model.replace(architecture="baseline"), cfg.data.observation)
    timer = EpochTimer(args.epochs)
    trainer = LifelongTrainer(model, timer, train, progress=False)
    trainer.train_task(0, "EmgBrake", TaskStorage.open(args.data), [])
    if world.main:  # the timer counts this rank's frames; every rank stepped on as many
        rates = [row["wall"] * world.size for row in timer.rows]
        args.out.write_text(json.dumps({"ranks": world.size, "epochs_samples_per_s": rates}))


def measure(ranks: int, args, out: Path) -> list[float]:
    """samples/s of every epoch but the first of one torchrun launch with ``ranks`` ranks."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(ranks),
           str(Path(__file__).resolve()), "--worker", "--config", args.config, "--data", str(args.data),
           "--epochs", str(args.epochs), "--out", str(out)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if proc.returncode:
        raise RuntimeError(f"{ranks} rank(s) failed:\n{proc.stderr[-3000:]}")
    return json.loads(out.read_text())["epochs_samples_per_s"][1:]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", default="default", help="study config whose model, observation and batch to use")
    p.add_argument("--frames", type=int, default=1024, help="frames of the synthetic task")
    p.add_argument("--epochs", type=int, default=3, help="epochs per launch (the first is a warm-up)")
    p.add_argument("--rounds", type=int, default=2, help="launches per world size (alternating)")
    p.add_argument("--ranks", default="1,2", help="world sizes to compare, the first the reference")
    p.add_argument("--json", type=Path, help="where to write the results")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--data", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        worker(args)
        return 0
    if args.epochs < 2:
        p.error("--epochs must be >= 2 (the first epoch is a warm-up)")
    sizes = [int(r) for r in args.ranks.split(",")]
    cfg = load_config(args.config)
    tmp = Path(tempfile.mkdtemp(prefix="bench_ddp_"))
    rates: dict[int, list[float]] = {r: [] for r in sizes}
    try:
        args.data = synthetic_storage(tmp / "EmgBrake", args.frames, cfg.data.observation).root
        for k in range(args.rounds):
            for r in sizes:
                rates[r] += measure(r, args, tmp / f"rank{r}_{k}.json")
                print(f"  round {k + 1}/{args.rounds}, {r} rank(s): {statistics.median(rates[r][-args.epochs + 1:]):.0f}"
                      " samples/s", file=sys.stderr, flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    median = {r: statistics.median(v) for r, v in rates.items()}
    ref = sizes[0]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"{args.frames} frames, global batch {cfg.train.batch_size}, config {args.config} (baseline model), "
          f"1 thread per rank, {os.cpu_count()} CPU(s), load average {load:.2f} at the end")
    print(f"{'ranks':>5} {'samples/s':>10} {'per rank':>9} {'ratio':>6}")
    for r in sizes:
        print(f"{r:>5} {median[r]:>10.1f} {median[r] / r:>9.1f} {median[r] / median[ref]:>6.2f}")
    if 2 in median and ref == 1:
        ratio = median[2] / median[1]
        print(f"2 ranks / 1 rank: {ratio:.2f}x ({'ok' if ratio >= 1.6 else 'below'} the 1.6x of issue 15)")
    if args.json is not None:
        write_json_atomic(args.json, {
            "samples_per_s": {str(r): round(median[r], 1) for r in sizes},
            "ratio_to_first": {str(r): round(median[r] / median[ref], 3) for r in sizes},
            "epochs": {str(r): rates[r] for r in sizes},
            "setup": {"config": args.config, "frames": args.frames, "batch_size": cfg.train.batch_size,
                      "epochs": args.epochs, "rounds": args.rounds, "cpus": os.cpu_count(), "load_average": load,
                      "torch": torch.__version__, "platform": platform.platform()}})
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
