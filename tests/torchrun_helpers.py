"""The ``dell`` command under torchrun: ``N`` ranks on this machine (gloo), in a subprocess.

:func:`torchrun_dell` runs the :data:`kill_helpers.DRIVER` under ``python -m
torch.distributed.run --standalone`` (a free rendezvous port on localhost), optionally with each
rank's model and strategy state saved after every task (``dump``) or with one rank SIGKILLing
itself on entering a chosen call (``kill``): torchrun then stops the other ranks and fails, as
it does when a rank dies.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import torch
from kill_helpers import DRIVER


def gloo_available() -> bool:
    """torch.distributed with the gloo backend (the CPU backend of a torchrun run)."""
    return torch.distributed.is_available() and torch.distributed.is_gloo_available()


def torchrun_dell(workdir: Path, *args: str, ranks: int = 2, dump: Path | None = None,
                  kill: tuple[str, int] | None = None, after: tuple[str, int] | None = None,
                  kill_rank: int = 0, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run ``dell ARGS`` on ``ranks`` torchrun ranks; the driver script goes to ``workdir``."""
    driver = workdir / "torchrun_driver.py"
    driver.write_text(DRIVER)
    spec = {"argv": list(args), "kill": None if kill is None else list(kill),
            "after": None if after is None else list(after), "rank": kill_rank,
            "dump": None if dump is None else str(dump)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(ranks),
           str(driver), json.dumps(spec)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


def leaves(obj, path: str = ""):
    """``(path, value)`` of every tensor and plain value inside nested dicts / lists / tuples."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from leaves(v, f"{path}/{k}")
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            yield from leaves(v, f"{path}/{i}")
    else:
        yield path, obj


def assert_same(a, b, what: str = "") -> None:
    """``a`` and ``b`` hold the same entries with bit-identical tensors and equal plain values."""
    pairs = list(zip(leaves(a), leaves(b), strict=True))
    assert pairs, f"{what}: nothing to compare"
    for (pa, va), (pb, vb) in pairs:
        assert pa == pb, f"{what}: {pa} vs {pb}"
        same = torch.equal(va, vb) if isinstance(va, torch.Tensor) else va == vb
        assert same, f"{what}: {pa} differs"


def rank_dumps(dump: Path, ranks: int = 2) -> dict[int, list[dict]]:
    """Task index → every rank's dumped state after that task (``weights_only`` loads)."""
    tasks = sorted({int(p.stem.split("_task")[1]) for p in dump.glob("rank*_task*.pt")})
    return {t: [torch.load(dump / f"rank{r}_task{t}.pt", weights_only=True) for r in range(ranks)]
            for t in tasks}
