"""Model speed benchmark: the TF++-style baseline against DeLL, at the ``default`` and ``paper`` sizes.

One run measures, per model (``baseline``, ``dell``) and size, in the same process:

* ``forward_ms_batch1``: median latency of one driving forward pass (eval mode, no gradients,
  auxiliary heads off, as :class:`dell_rl.modules.DrivingPolicy` runs it), batch 1;
* ``train_samples_per_s``: samples per second of a full training step (forward with the aux
  heads, the model's loss of :mod:`dell_rl.objectives`, backward, Adam step);
* ``params``: parameter count;
* ``peak_memory_mb``: peak memory of the training step (CUDA: ``max_memory_allocated``; CPU:
  growth of the process' peak RSS over the run of that model, a coarse upper bound),

and the ratio of DeLL's training-step time to the baseline's (the issue asks for <= 1.3×).
DeLL runs with ``--anchors`` active anchors in each knowledge space. The paper's reference
(26.29 ms forward, 1.69 GB inference memory, on an NVIDIA L40 with camera + LiDAR inputs) is
printed beside the ``paper`` rows; it is a different input and machine, shown for scale only.

Usage::

    python benchmarks/model.py --json runs/bench_model.json            # CPU, 1 thread
    python benchmarks/model.py --device cuda --batch-size 32 --json runs/bench_model_gpu.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from dell_rl.data import keys
from dell_rl.modules import DeLLModel, ModelConfig, make_model
from dell_rl.objectives import BaselineLoss, DeLLLoss, total_loss

PAPER = {"forward_ms_batch1": 26.29, "inference_memory_gb": 1.69}


def synthetic_batch(batch: int, device: torch.device, seed: int = 0) -> TensorDict:
    """Random frames with every key the losses read (values do not matter for timing)."""
    g = torch.Generator().manual_seed(seed)
    spec = keys.ObservationSpec()
    shapes = spec.shapes()
    td = TensorDict({}, batch_size=[batch])
    for key in (keys.OBS_BEV, keys.OBS_OBJECTS, keys.OBS_EGO, keys.EXPERT_WAYPOINTS, keys.AUX_BOXES):
        td.set(key, torch.rand(batch, *shapes[key], generator=g))
    td.set(keys.EXPERT_TARGET_SPEED, torch.randint(0, keys.NUM_SPEED_CLASSES, (batch,), generator=g))
    td.set(keys.AUX_BEV_SEMANTIC, torch.randint(0, len(keys.BEV_SEMANTIC_CLASSES),
                                                shapes[keys.AUX_BEV_SEMANTIC], generator=g).expand(batch, -1, -1).clone())
    td.set(keys.AUX_BOXES_MASK, torch.rand(batch, spec.max_objects, generator=g) < 0.3)
    return td.to(device)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bench(arch: str, size: str, args, device: torch.device) -> dict:
    torch.manual_seed(0)
    cfg = ModelConfig.from_size(size, architecture=arch)
    model = make_model(cfg).to(device)
    if isinstance(model, DeLLModel):
        g = torch.Generator().manual_seed(0)
        n_f = min(args.anchors, cfg.feature_anchors_max)
        n_t = min(args.anchors, cfg.trajectory_anchors_max)
        model.feature_space.set_anchors(torch.randn(n_f, cfg.fused_dim, generator=g))
        model.trajectory_space.set_anchors(torch.randn(n_t, 10, 2, generator=g) * 5)
        loss = DeLLLoss(model)
    else:
        loss = BaselineLoss(model)
    params = sum(p.numel() for p in model.parameters())
    data = synthetic_batch(args.batch_size, device)
    one = synthetic_batch(1, device).select(*model.in_keys)

    # driving forward, batch 1
    model.eval()
    model.compute_aux = False
    times = []
    with torch.no_grad():
        for i in range(args.warmup + args.forward_iters):
            _sync(device)
            t = time.perf_counter()
            model(one.clone())
            _sync(device)
            if i >= args.warmup:
                times.append((time.perf_counter() - t) * 1000)
    model.train()
    model.compute_aux = True
    forward_ms = statistics.median(times)

    # training step
    opt = torch.optim.Adam(loss.parameters(), lr=1e-4)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    rss0 = _peak_rss_mb()
    step_times = []
    for i in range(args.warmup + args.train_iters):
        _sync(device)
        t = time.perf_counter()
        out = loss(data)
        opt.zero_grad(set_to_none=True)
        total_loss(out).backward()
        opt.step()
        _sync(device)
        if i >= args.warmup:
            step_times.append(time.perf_counter() - t)
    step_s = statistics.median(step_times)
    if device.type == "cuda":
        peak = torch.cuda.max_memory_allocated(device) / 2**20
    else:
        peak = max(_peak_rss_mb() - rss0, 0.0)
    return {
        "model": arch,
        "size": size,
        "forward_ms_batch1": round(forward_ms, 3),
        "train_step_ms": round(step_s * 1000, 2),
        "train_samples_per_s": round(args.batch_size / step_s, 2),
        "params": params,
        "peak_memory_mb": round(peak, 1),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--json", type=Path, required=True, help="where to write the results")
    p.add_argument("--sizes", nargs="+", default=["default", "paper"], choices=["tiny", "default", "paper"])
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (stable numbers)")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--anchors", type=int, default=32, help="active anchors per knowledge space")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--forward-iters", type=int, default=20)
    p.add_argument("--train-iters", type=int, default=5)
    args = p.parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cpu":
        torch.set_num_threads(args.threads)
    rows = []
    for size in args.sizes:
        for arch in ("baseline", "dell"):
            rows.append(bench(arch, size, args, device))
            print(f"  measured {arch}/{size}", file=sys.stderr, flush=True)
    ratios = {}
    for size in args.sizes:
        base = next(r for r in rows if r["size"] == size and r["model"] == "baseline")
        dell = next(r for r in rows if r["size"] == size and r["model"] == "dell")
        ratios[size] = {
            "train_step": round(dell["train_step_ms"] / base["train_step_ms"], 3),
            "forward_batch1": round(dell["forward_ms_batch1"] / base["forward_ms_batch1"], 3),
        }
    header = f"{'model':<9}{'size':<9}{'fwd ms (b=1)':>13}{'train samp/s':>14}{'params':>12}{'peak MB':>10}"
    print(header)
    for r in rows:
        line = (f"{r['model']:<9}{r['size']:<9}{r['forward_ms_batch1']:>13.2f}"
                f"{r['train_samples_per_s']:>14.1f}{r['params']:>12,}{r['peak_memory_mb']:>10.1f}")
        if r["size"] == "paper":
            line += (f"   paper (DeLL, L40, camera+LiDAR): {PAPER['forward_ms_batch1']} ms, "
                     f"{PAPER['inference_memory_gb']} GB")
        print(line)
    for size, r in ratios.items():
        ok = "ok" if r["train_step"] <= 1.3 else "OVER 1.3x"
        print(f"DeLL / baseline at {size}: train step {r['train_step']:.2f}x ({ok}), "
              f"forward {r['forward_batch1']:.2f}x")
    result = {
        "rows": rows,
        "ratios_dell_over_baseline": ratios,
        "paper_reference": PAPER,
        "setup": {
            "device": str(device), "threads": torch.get_num_threads(), "batch_size": args.batch_size,
            "anchors": args.anchors, "torch": torch.__version__, "platform": platform.platform(),
            "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
        },
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=args.json.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(result, f, indent=2)
    os.replace(tmp, args.json)
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
