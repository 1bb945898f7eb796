"""Fault drills: run the ``dell`` command in a subprocess and SIGKILL it at a chosen moment.

Two ways to choose the moment:

- :func:`kill_when` polls from outside (a file appears, a checkpoint reaches a task) and kills
  the process then: what a user's Ctrl-\\ or an OOM killer does.
- :func:`dell_killed` makes the process SIGKILL itself on entering the ``n``-th call of a
  function (``"module:Class.method"``), optionally counting only after the ``m``-th call of
  another one, so a drill lands inside a DPMM refit of a given epoch, inside an evaluation, or
  between two runs of a benchmark every time, whatever the machine's speed.

Also the comparison the drills make: :func:`strip_timings` drops what differs between two runs
of the same seed (wall times, versions).

The driver (:data:`DRIVER`) also runs under torchrun (:mod:`torchrun_helpers`): ``rank`` limits
the kill to one rank, ``dump`` saves each rank's model and strategy state after every task.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable

#: keys (substrings) of results that may differ between two runs of the same seed
TIMING_KEYS = ("wall_time", "started", "versions", "eval_wall_time_s")

DRIVER = r"""
import importlib, json, os, signal, sys

spec = json.loads(sys.argv[1])
rank = os.environ.get("RANK", "0")


def patch(target, hook, after=None):
    module, _, attr = target.partition(":")
    owner = importlib.import_module(module)
    *path, name = attr.split(".")
    for part in path:
        owner = getattr(owner, part)
    original = getattr(owner, name)

    def wrapped(*args, **kwargs):
        hook()
        result = original(*args, **kwargs)
        if after is not None:
            after(args, result)
        return result

    setattr(owner, name, wrapped)


calls = {"after": 0, "kill": 0}
armed = spec["after"] is None


def arm():
    global armed
    calls["after"] += 1
    armed = armed or calls["after"] >= spec["after"][1]


def kill():
    if armed:
        calls["kill"] += 1
        if calls["kill"] == spec["kill"][1]:
            os.kill(os.getpid(), signal.SIGKILL)


if spec["kill"] is not None and spec.get("rank") in (None, int(rank)):
    if spec["after"] is not None:
        patch(spec["after"][0], arm)
    patch(spec["kill"][0], kill)
if spec.get("dump"):
    import torch


    def dump(args, result):
        trainer, index = args[0], args[1]
        torch.save({"model": trainer.model.state_dict(), "strategy": trainer.strategy.state_dict()},
                   os.path.join(spec["dump"], f"rank{rank}_task{index}.pt"))


    patch("dell_rl.trainers.trainer:LifelongTrainer.train_task", lambda: None, after=dump)
from dell_rl.cli import main

sys.exit(main(spec["argv"]))
"""


#: the ``dell`` console script, as the installed entry point calls it
DELL = [sys.executable, "-c", "import sys; from dell_rl.cli import main; sys.exit(main(sys.argv[1:]))"]


def dell(*args: str, **kw) -> subprocess.CompletedProcess:
    """Run the ``dell`` command with ``ARGS`` in a subprocess."""
    return subprocess.run([*DELL, *args], capture_output=True, text=True, timeout=240, **kw)


def dell_popen(*args: str) -> subprocess.Popen:
    """Start ``dell ARGS`` in a subprocess (stderr kept for the failure message)."""
    return subprocess.Popen([*DELL, *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def dell_killed(kill: tuple[str, int], *args: str, after: tuple[str, int] | None = None,
                timeout: float = 240) -> subprocess.CompletedProcess:
    """Run ``dell ARGS``, SIGKILLed on entering call ``kill[1]`` of ``kill[0]`` (counted from the
    ``after[1]``-th call of ``after[0]`` on, if given); asserts that the kill happened.

    Example: inside the third feature refit, at its second memoVB lap::

        dell_killed(("dell_rl.dpmm.mixture:DPMM._pass", 1), "lifelong", ...,
                    after=("dell_rl.trainers.refit:KnowledgeSpaceRefit.refit_features", 3))
    """
    spec = {"kill": list(kill), "after": None if after is None else list(after), "argv": list(args)}
    proc = subprocess.run([sys.executable, "-c", DRIVER, json.dumps(spec)], capture_output=True,
                          text=True, timeout=timeout)
    assert proc.returncode == -signal.SIGKILL, (
        f"dell {' '.join(args)} was not killed at {kill} (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
    return proc


def kill_when(proc: subprocess.Popen, ready: Callable[[], object], timeout: float = 240,
              settle: float = 0.0, what: str = "the moment to kill") -> object:
    """SIGKILL ``proc`` once ``ready()`` returns something truthy (returned), polling every 50 ms
    (``settle`` seconds more before the kill); fails with the process's stderr if it ends or
    ``timeout`` passes first."""
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            found = ready()
            if found:
                time.sleep(settle)
                os.kill(proc.pid, signal.SIGKILL)
                return found
            if proc.poll() is not None:
                raise AssertionError(f"the process ended before {what}: {proc.stderr.read().decode()[-3000:]}")
            time.sleep(0.05)
        raise AssertionError(f"{what} did not come within {timeout} s")
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)


def strip_timings(obj):
    """Results without what may differ between two runs of the same seed (timings, versions)."""
    if isinstance(obj, dict):
        return {k: strip_timings(v) for k, v in obj.items() if not any(t in k for t in TIMING_KEYS)}
    if isinstance(obj, list):
        return [strip_timings(v) for v in obj]
    return obj
