"""How this package starts worker processes: the evaluation's fork from a forkserver; one thread each.

The evaluation's workers (:func:`dell_rl.evaluation.evaluate`) start from :func:`worker_context`:
a ``forkserver`` that imported torch and this package once per process (:data:`WORKER_IMPORTS`),
where the platform has one, else ``spawn``. A spawned worker starts a fresh interpreter, imports
them all (about 3 s on the 2-core machine) and tears them down at its exit (about 1.4 s more),
once per worker and evaluation; a worker forked from the server has them imported already and
leaves with ``os._exit``. The server is a single-threaded process that runs no torch op, so
forking it is safe (forking this process, with its threads, would not be). It starts with the
first evaluation and keeps the environment it started with, which
:func:`single_threaded_children` makes one BLAS / OpenMP thread, and the modules it imported:
code edited after a process's first evaluation (a notebook's ``autoreload``) reaches its
workers only in a new process or with ``start_method="spawn"``.

The evaluation hands its workers the policy as pickled bytes. torchrl's multi-process
collectors (:mod:`dell_rl.collectors.collect`) hand theirs the policy object, whose tensors
travel as shared-memory file descriptors, and a forkserver passes all of a worker's
descriptors in one message, which Linux caps at 253 (``SCM_MAX_FD``): a DeLL policy has 307
tensor storages, and its DAgger round's workers died at start. The collectors keep torchrl's
``spawn`` (which passes descriptors another way) and use only the thread helpers here.

Example:
    >>> from dell_rl.evaluation.workers import worker_context
    >>> worker_context("spawn").get_start_method()
    'spawn'
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
from collections.abc import Iterator

import torch

__all__ = ["WORKER_IMPORTS", "one_torch_thread", "single_threaded_children", "worker_context"]

#: what a worker imports before it works: the forkserver imports them once for all workers
WORKER_IMPORTS = ("dell_rl", "dell_rl.modules.policy", "dell_rl.evaluation.evaluate")
#: thread-pool sizes of the numeric libraries, read when a worker (or the server) imports them
_THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
_METHODS = ("forkserver", "spawn")


def worker_context(start_method: str | None = None):
    """The multiprocessing context of ``start_method`` (default ``"forkserver"`` where the
    platform has it, else ``"spawn"``), with :data:`WORKER_IMPORTS` as the forkserver's preloads.

    Raises:
        ValueError: a start method other than ``"forkserver"`` or ``"spawn"``.
    """
    if start_method is None:
        start_method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
    if start_method not in _METHODS:
        raise ValueError(f"start_method must be 'forkserver' or 'spawn', got {start_method!r} (a "
                         "forked copy of this process would inherit its threads)")
    ctx = mp.get_context(start_method)
    if start_method == "forkserver":
        ctx.set_forkserver_preload(list(WORKER_IMPORTS))
    return ctx


@contextlib.contextmanager
def single_threaded_children() -> Iterator[None]:
    """Worker processes (and a forkserver) started in the block get one BLAS / OpenMP thread.

    Two workers with a default-sized OpenBLAS pool each oversubscribe the cores and ran the
    routes 2-3x slower than one process; the variables must be set before the child imports
    numpy, so they are set around the start and restored afterwards. A forkserver that other
    code of this process started before keeps that code's environment and preloads.
    """
    saved = {k: os.environ.get(k) for k in _THREAD_ENV}
    os.environ.update({k: "1" for k in _THREAD_ENV})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@contextlib.contextmanager
def one_torch_thread() -> Iterator[None]:
    """torch on one thread for the block, as in every worker process: a policy's float
    rounding (and so the route it drives) does not depend on where it runs."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)
