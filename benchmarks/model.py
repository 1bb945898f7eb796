"""Model speed benchmark: the TF++-style baseline against DeLL, at the ``default`` and ``paper`` sizes.

One run measures, per model (``baseline``, ``dell``) and size, in the same process:

* ``forward_ms_batch1``: median latency of one driving forward pass (eval mode, no gradients,
  auxiliary heads off, as :class:`dell_rl.modules.DrivingPolicy` runs it), batch 1;
* ``train_samples_per_s``: samples per second of a full training step as the trainer runs it
  (forward with the aux heads, the model's loss of :mod:`dell_rl.objectives`, backward, the
  trainer's fused AdamW step), at the study's batch size (32) by default;
* ``params``: parameter count;
* ``peak_memory_mb``: peak memory of the training step (CUDA: ``max_memory_allocated``; CPU:
  growth of the process' peak RSS over that model's warm-up, a coarse upper bound; the model
  measured second reuses memory the first freed, so its CPU figure reads low),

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
import platform
import resource
import statistics
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from dell_rl.data import keys
from dell_rl.data.atomic import write_json_atomic
from dell_rl.modules import DeLLModel, ModelConfig, make_model
from dell_rl.objectives import BaselineLoss, DeLLLoss, total_loss
from dell_rl.trainers import TrainConfig, make_optimizer

PAPER = {"forward_ms_batch1": 26.29, "inference_memory_gb": 1.69}


def synthetic_batch(batch: int, device: torch.device, seed: int = 0) -> TensorDict:
    """Random frames with every key the losses read (values do not matter for timing)."""
    g = torch.Generator().manual_seed(seed)
    spec = keys.ObservationSpec()
    shapes = spec.shapes()
    td = TensorDict({}, batch_size=[batch])
    for key in (keys.OBS_BEV, keys.OBS_OBJECTS, keys.OBS_EGO, keys.EXPERT_WAYPOINTS, keys.AUX_BOXES):
        td.set(key, torch.rand(batch, *shapes[key], generator=g))
    td.set(keys.EXPERT_TARGET_SPEED, 30.0 * torch.rand(batch, generator=g))
    td.set(keys.AUX_BEV_SEMANTIC, torch.randint(0, len(keys.BEV_SEMANTIC_CLASSES),
                                                shapes[keys.AUX_BEV_SEMANTIC], generator=g).expand(batch, -1, -1).clone())
    td.set(keys.AUX_BOXES_MASK, torch.rand(batch, spec.max_objects, generator=g) < 0.3)
    return td.to(device)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class _Subject:
    """One model of the comparison with its loss, optimizer and data, ready to be timed."""

    def __init__(self, arch: str, size: str, args, device: torch.device) -> None:
        torch.manual_seed(0)
        cfg = ModelConfig.from_size(size, architecture=arch)
        self.arch, self.size, self.device = arch, size, device
        self.model = model = make_model(cfg).to(device)
        if isinstance(model, DeLLModel):
            g = torch.Generator().manual_seed(0)
            n_f = min(args.anchors, cfg.feature_anchors_max)
            n_t = min(args.anchors, cfg.trajectory_anchors_max)
            model.feature_space.set_anchors(torch.randn(n_f, cfg.fused_dim, generator=g))
            model.trajectory_space.set_anchors(torch.randn(n_t, 10, 2, generator=g) * 5)
            self.loss = DeLLLoss(model)
        else:
            self.loss = BaselineLoss(model)
        self.params = sum(p.numel() for p in model.parameters())
        self.data = synthetic_batch(args.batch_size, device)
        self.one = synthetic_batch(1, device).select(*model.in_keys)
        self.opt = make_optimizer(self.loss.parameters(), TrainConfig())
        self.forward_ms: list[float] = []
        self.step_s: list[float] = []
        self.peak_mb = 0.0

    def forward(self, record: bool) -> None:
        """One driving forward pass at batch 1 (eval mode, no aux heads, no gradients)."""
        self.model.eval()
        self.model.compute_aux = False
        with torch.no_grad():
            _sync(self.device)
            t = time.perf_counter()
            self.model(self.one.clone())
            _sync(self.device)
        if record:
            self.forward_ms.append((time.perf_counter() - t) * 1000)
        self.model.train()
        self.model.compute_aux = True

    def train_step(self, record: bool) -> None:
        _sync(self.device)
        t = time.perf_counter()
        out = self.loss(self.data)
        self.opt.zero_grad(set_to_none=True)
        total_loss(out).backward()
        self.opt.step()
        _sync(self.device)
        if record:
            self.step_s.append(time.perf_counter() - t)

    def row(self, batch_size: int) -> dict:
        step_s = statistics.median(self.step_s)
        return {
            "model": self.arch,
            "size": self.size,
            "forward_ms_batch1": round(statistics.median(self.forward_ms), 3),
            "train_step_ms": round(step_s * 1000, 2),
            "train_samples_per_s": round(batch_size / step_s, 2),
            "params": self.params,
            "peak_memory_mb": round(self.peak_mb, 1),
        }


def bench_size(size: str, args, device: torch.device) -> list[dict]:
    """Baseline and DeLL at one size. Warm-up (and the memory reading) one model after the
    other; then the timed forward passes and training steps alternate between the two models,
    so a change of machine load hits both alike and the ratio stays meaningful."""
    subjects = [_Subject(arch, size, args, device) for arch in ("baseline", "dell")]
    for sub in subjects:
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        rss0 = _peak_rss_mb()
        for _ in range(args.warmup):
            sub.forward(record=False)
            sub.train_step(record=False)
        sub.peak_mb = (torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda"
                       else max(_peak_rss_mb() - rss0, 0.0))
    for _ in range(args.forward_iters):
        for sub in subjects:
            sub.forward(record=True)
    for _ in range(args.train_iters):
        for sub in subjects:
            sub.train_step(record=True)
    return [sub.row(args.batch_size) for sub in subjects]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--json", type=Path, required=True, help="where to write the results")
    p.add_argument("--sizes", nargs="+", default=["default", "paper"], choices=["tiny", "default", "paper"])
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (stable numbers)")
    p.add_argument("--batch-size", type=int, default=TrainConfig().batch_size)
    p.add_argument("--anchors", type=int, default=32, help="active anchors per knowledge space")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--forward-iters", type=int, default=20)
    p.add_argument("--train-iters", type=int, default=10)
    args = p.parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cpu":
        torch.set_num_threads(args.threads)
    rows = []
    for size in args.sizes:
        rows += bench_size(size, args, device)
        print(f"  measured {size}", file=sys.stderr, flush=True)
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
    write_json_atomic(args.json, result)
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
