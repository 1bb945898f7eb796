"""Execution backends of collection and evaluation: this machine's processes, or a Ray cluster.

``local`` (the default) runs workers as processes of this machine (the collectors' spawned, the
evaluation's forked from a forkserver: :mod:`dell_rl.evaluation.workers`). ``ray`` runs them
as Ray actors / tasks on the cluster that :func:`ray_session` connects to: the one
``RAY_ADDRESS`` names (``ray start --head`` prints it; ``--ray-address`` on the commands sets
it), else a Ray instance started on this machine for the duration of the call. Ray is an
optional extra (``pip install 'dell-rl[ray]'``); without it only ``local`` is available and
asking for ``ray`` says how to install it. Both backends write the same storages and the same
evaluation records (route order and worker shares do not depend on where a worker runs).

Example:
    >>> from dell_rl.cluster import check_backend
    >>> check_backend("local")
    'local'
    >>> check_backend("slurm")
    Traceback (most recent call last):
    ...
    ValueError: backend must be one of local, ray; got 'slurm'
"""

from __future__ import annotations

import contextlib
import os
import socket
from collections.abc import Iterator

__all__ = ["BACKENDS", "check_backend", "import_ray", "ray_session"]

#: the execution backends of ``dell collect`` / ``dell eval`` (``--backend``)
BACKENDS = ("local", "ray")
_INSTALL = "pip install 'dell-rl[ray]' (or pip install ray)"


def check_backend(backend: str) -> str:
    """``backend`` if it is one of :data:`BACKENDS`; a ``ValueError`` naming them otherwise."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}; got {backend!r}")
    return backend


def import_ray():
    """The ``ray`` module, or an ``ImportError`` that says how to install it."""
    try:
        import ray
    except ImportError as err:
        raise ImportError(f"backend 'ray' needs Ray, which is not installed: {_INSTALL}") from err
    return ray


def _unreachable(address: str, err: BaseException) -> ConnectionError:
    return ConnectionError(
        f"no Ray cluster answers at {address!r} ({err}); start one with `ray start --head` "
        "and pass the address it prints (--ray-address or RAY_ADDRESS), or leave both unset "
        "to run Ray on this machine"
    )


def _check_reachable(address: str, timeout: float = 5.0) -> None:
    """A ``ConnectionError`` unless something listens at ``host:port`` (Ray itself retries an
    unreachable address for minutes without a word)."""
    hostport = address.split("://", 1)[-1]
    if hostport == "auto" or ":" not in hostport:
        return  # "auto" is resolved by Ray from the local session files
    host, _, port = hostport.rpartition(":")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except (OSError, ValueError) as err:
        raise _unreachable(address, err) from None


@contextlib.contextmanager
def ray_session(address: str | None = None) -> Iterator:
    """Ray, connected for the duration of the block.

    Args:
        address: the cluster to join (``"auto"``, ``"host:6379"``, ``"ray://host:10001"``);
            default ``RAY_ADDRESS``, else a Ray instance started on this machine and stopped at
            the end of the block. A session that is already connected is used as it is.

    Raises:
        ImportError: Ray is not installed.
        ConnectionError: no cluster answers at ``address`` (the message names it).
    """
    ray = import_ray()
    if ray.is_initialized():
        yield ray
        return
    address = address or os.environ.get("RAY_ADDRESS") or None
    if address is not None:
        _check_reachable(address)
    else:
        # a Ray started here runs its workers at nice 15; they do all the work, and on a loaded
        # 2-core machine `import torch` took 90-100 s in them against 5 s at nice 0
        os.environ.setdefault("RAY_worker_niceness", "0")
    # the workers import dell_rl from wherever this process does (an editable checkout too)
    runtime_env = {"env_vars": {k: "1" for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}}
    try:
        ray.init(address=address, include_dashboard=False, log_to_driver=False,
                 configure_logging=False, runtime_env=runtime_env)
    except ConnectionError as err:
        raise _unreachable(address, err) from None
    try:
        yield ray
    finally:
        ray.shutdown()
