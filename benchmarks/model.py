"""Model speed benchmark: the TF++-style baseline against DeLL, at the ``default`` and ``paper`` sizes.

One run measures, per model (``baseline``, ``dell``) and size, in the same process:

* ``forward_ms``: median latency of one driving forward pass (eval mode, no gradients,
  auxiliary heads off, as :class:`dell_rl.modules.DrivingPolicy` runs it), batch 1 (or
  ``--forward-batch``: 8 is an evaluation worker's lockstep batch);
* ``train_samples_per_s``: samples per second of a full training step as the trainer runs it
  (forward with the aux heads, the model's loss of :mod:`dell_rl.objectives`, backward, the
  trainer's fused AdamW step), at the study's batch size (32) by default; a study config's
  model (``--sizes cpu``) trains as its ``train.aux_coef`` says (0: no aux heads);
* ``params``: parameter count;
* ``peak_memory_mb``: peak memory of the training step (CUDA: ``max_memory_allocated``; CPU:
  growth of the process' peak RSS over that model's warm-up, a coarse upper bound; the model
  measured second reuses memory the first freed, so its CPU figure reads low),

and the ratio of DeLL's training-step time to the baseline's (the issue asks for <= 1.3×).
DeLL runs with ``--anchors`` active anchors in each knowledge space. The paper's reference
(26.29 ms forward, 1.69 GB inference memory, on an NVIDIA L40 with camera + LiDAR inputs) is
printed beside the ``paper`` rows; it is a different input and machine, shown for scale only.
``--contiguous-reference`` times every model a second time with its convolutions in the
contiguous (NCHW) layout they had before the models were built channels-last, alternating with
the channels-last one, and prints the speed-up.

Usage::

    python benchmarks/model.py --json runs/bench_model.json            # CPU, 1 thread
    python benchmarks/model.py --device cuda --batch-size 32 --json runs/bench_model_gpu.json
    python benchmarks/model.py --sizes cpu --batch-size 64 --contiguous-reference --json runs/bench_model_cpu.json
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
from dell_rl.study.config import load_config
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


def _model_config(size: str, arch: str) -> tuple[ModelConfig, bool]:
    """The model config of a size (``tiny``, ``default``, ``paper``) or of a study config's
    ``model:`` section (``cpu``), and whether its training computes the aux heads."""
    if size in ("tiny", "default", "paper"):
        return ModelConfig.from_size(size, architecture=arch), True
    study = load_config(size)
    return study.model.replace(architecture=arch), study.train.aux_coef > 0


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class _Subject:
    """One model of the comparison with its loss, optimizer and data, ready to be timed."""

    def __init__(self, arch: str, size: str, args, device: torch.device, layout: str = "channels_last") -> None:
        torch.manual_seed(0)
        cfg, self.aux = _model_config(size, arch)
        self.arch, self.size, self.device, self.layout = arch, size, device, layout
        self.model = model = make_model(cfg).to(device)
        if layout == "contiguous":  # the convolutions as they ran before channels-last
            model.to(memory_format=torch.contiguous_format)
        model.compute_aux = self.aux
        if isinstance(model, DeLLModel):
            g = torch.Generator().manual_seed(0)
            n_f = min(args.anchors, cfg.feature_anchors_max)
            n_t = min(args.anchors, cfg.trajectory_anchors_max)
            model.feature_space.set_anchors(torch.randn(n_f, cfg.fused_dim, generator=g))
            model.trajectory_space.set_anchors(torch.randn(n_t, 10, 2, generator=g) * 5)
            self.loss = DeLLLoss(model)
        else:
            self.loss = BaselineLoss(model)
        if not self.aux:  # the trainer with train.aux_coef 0 (the cpu config)
            self.loss.sem_coef = self.loss.det_coef = 0.0
        self.params = sum(p.numel() for p in model.parameters())
        self.data = synthetic_batch(args.batch_size, device)
        self.one = synthetic_batch(args.forward_batch, device).select(*model.in_keys)
        self.opt = make_optimizer(self.loss.parameters(), TrainConfig())
        self.forward_ms: list[float] = []
        self.step_s: list[float] = []
        self.peak_mb = 0.0

    def forward(self, record: bool) -> None:
        """One driving forward pass at ``--forward-batch`` (eval mode, no aux heads, no gradients)."""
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
        self.model.compute_aux = self.aux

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
            "layout": self.layout,
            "forward_ms": round(statistics.median(self.forward_ms), 3),
            "train_step_ms": round(step_s * 1000, 2),
            "train_samples_per_s": round(batch_size / step_s, 2),
            "params": self.params,
            "peak_memory_mb": round(self.peak_mb, 1),
        }


def bench_size(size: str, args, device: torch.device) -> list[dict]:
    """Baseline and DeLL at one size (each also with contiguous convolutions, with
    ``--contiguous-reference``). Warm-up (and the memory reading) one model after the other;
    then the timed forward passes and training steps alternate between the models, so a change
    of machine load hits all alike and the ratios stay meaningful."""
    layouts = ["channels_last", "contiguous"] if args.contiguous_reference else ["channels_last"]
    subjects = [_Subject(arch, size, args, device, layout) for arch in ("baseline", "dell") for layout in layouts]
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
    p.add_argument("--sizes", nargs="+", default=["default", "paper"],
                   help="model sizes (tiny, default, paper) or study configs whose model: to time (cpu)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (stable numbers)")
    p.add_argument("--batch-size", type=int, default=TrainConfig().batch_size)
    p.add_argument("--anchors", type=int, default=32, help="active anchors per knowledge space")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--forward-iters", type=int, default=20)
    p.add_argument("--train-iters", type=int, default=10)
    p.add_argument("--forward-batch", type=int, default=1,
                   help="frames of the timed driving forward (8: an evaluation worker's lockstep batch)")
    p.add_argument("--contiguous-reference", action="store_true",
                   help="also time every model with contiguous (NCHW) convolutions, as before "
                        "channels-last, and print the speed-up")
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
        mine = {(r["model"], r["layout"]): r for r in rows if r["size"] == size}
        base, dell = mine["baseline", "channels_last"], mine["dell", "channels_last"]
        ratios[size] = {
            "train_step": round(dell["train_step_ms"] / base["train_step_ms"], 3),
            "forward": round(dell["forward_ms"] / base["forward_ms"], 3),
        }
        for arch in ("baseline", "dell"):
            if (arch, "contiguous") in mine:
                old, new = mine[arch, "contiguous"], mine[arch, "channels_last"]
                ratios[size][f"{arch}_channels_last_speedup"] = {
                    "train_step": round(old["train_step_ms"] / new["train_step_ms"], 3),
                    "forward": round(old["forward_ms"] / new["forward_ms"], 3)}
    fwd = f"fwd ms (b={args.forward_batch})"
    header = f"{'model':<9}{'size':<9}{'layout':<15}{fwd:>13}{'train samp/s':>14}{'params':>12}{'peak MB':>10}"
    print(header)
    for r in rows:
        line = (f"{r['model']:<9}{r['size']:<9}{r['layout']:<15}{r['forward_ms']:>13.2f}"
                f"{r['train_samples_per_s']:>14.1f}{r['params']:>12,}{r['peak_memory_mb']:>10.1f}")
        if r["size"] == "paper" and args.forward_batch == 1:
            line += (f"   paper (DeLL, L40, camera+LiDAR): {PAPER['forward_ms_batch1']} ms, "
                     f"{PAPER['inference_memory_gb']} GB")
        print(line)
    for size, r in ratios.items():
        ok = "ok" if r["train_step"] <= 1.3 else "OVER 1.3x"
        print(f"DeLL / baseline at {size}: train step {r['train_step']:.2f}x ({ok}), "
              f"forward {r['forward']:.2f}x")
        for arch in ("baseline", "dell"):
            if f"{arch}_channels_last_speedup" in r:
                up = r[f"{arch}_channels_last_speedup"]
                print(f"channels-last / contiguous, {arch} at {size}: train step {up['train_step']:.2f}x "
                      f"faster, forward {up['forward']:.2f}x")
    result = {
        "rows": rows,
        "ratios_dell_over_baseline": ratios,
        "paper_reference": PAPER,
        "setup": {
            "device": str(device), "threads": torch.get_num_threads(), "batch_size": args.batch_size,
            "forward_batch": args.forward_batch,
            "anchors": args.anchors, "torch": torch.__version__, "platform": platform.platform(),
            "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
        },
    }
    write_json_atomic(args.json, result)
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
