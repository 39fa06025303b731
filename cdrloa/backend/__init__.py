"""Execution backends: where the independent jobs of a command run (training runs of
``cdrloa reproduce`` and ``cdrloa sweep``, scenario chunks of ``cdrloa validate``).

- ``LocalBackend(workers)``: a pool of worker processes on this machine (the default; no Ray);
- ``RayBackend(workers)``: Ray tasks, on a local Ray instance or, with ``RAY_ADDRESS`` set, on
  the cluster it names (``pip install 'cdrloa[distributed]'``). Ray is imported only here, and
  only when a ``RayBackend`` is made.

Both run ``fn(*args)`` with picklable arguments (pass paths, not FMU instances or onnxruntime
sessions: each worker opens its own) and give the results in the order of the inputs:

    with make_backend("local", workers=2) as backend:
        results = backend.map(train_or_reuse, configs, run_dirs)

A worker process that dies while running a task (killed, out of memory) has the task run again
on another worker, up to ``max_retries`` times; an exception raised by ``fn`` is not retried:
``map`` raises it (``return_exceptions=True``: returns it in the task's place).

Thread hygiene: every worker runs with ``OMP_NUM_THREADS``, ``MKL_NUM_THREADS``,
``OPENBLAS_NUM_THREADS`` and ``CDRLOA_TORCH_THREADS`` set to 1 (``THREAD_ENV``) and one torch
thread (``configure_torch_threads(1)`` once torch is loaded); onnxruntime sessions already run
one thread without spinning (``cdrloa.policy.onnx_policy.session_options``). N workers use N cores.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any

from .base import (
    BACKENDS,
    DEFAULT_MAX_RETRIES,
    THREAD_ENV,
    TRAINING_PRELOAD,
    Backend,
    BackendError,
    WorkerDied,
    at_worker_exit,
    check_preload,
    check_workers,
    default_workers,
    worker_info,
    worker_setup,
)


def make_backend(
    name: str | Backend = "local",
    workers: int | None = None,
    *,
    max_retries: int = DEFAULT_MAX_RETRIES,
    preload: Sequence[str] | None = None,
    tune: bool = False,
) -> Backend:
    """``local`` (``workers`` processes, default one per core) or ``ray`` (``workers`` tasks at
    once, default: the cluster's CPUs; a locally started Ray gets ``workers`` CPUs). A
    ``Backend`` is returned as it is.

    ``preload``: the modules the tasks will need (default ``TRAINING_PRELOAD``), imported once
    by the local pool's forkserver before it forks the first worker (see ``LocalBackend``),
    and on Ray by each task worker before the backend is returned (Ray Tune's trials run in
    processes of their own, which import them with their first trial). ``tune``: the
    backend will run Ray Tune grids (``RayBackend(tune=True)``; nothing for the local pool)."""
    if isinstance(name, Backend):
        return name
    check_workers(workers)
    preload = check_preload(preload)
    if name == "local":
        from .local import LocalBackend

        return LocalBackend(workers, max_retries=max_retries, preload=preload)
    if name == "ray":
        from .ray_backend import RayBackend

        return RayBackend(workers, max_retries=max_retries, preload=preload, tune=tune)
    raise BackendError(f"--backend {name!r} must be one of {', '.join(BACKENDS)}")


@contextmanager
def using_backend(
    name: str | Backend = "local", workers: int | None = None, **options: Any
) -> Iterator[Backend]:
    """``make_backend(name, workers, **options)`` for a ``with`` block, closed at its end,
    unless ``name`` is a ``Backend``: whoever made that one closes it."""
    backend = make_backend(name, workers, **options)
    try:
        yield backend
    finally:
        if backend is not name:
            backend.close()


def __getattr__(name: str):  # LocalBackend, RayBackend without importing them up front
    if name == "LocalBackend":
        from .local import LocalBackend

        return LocalBackend
    if name == "RayBackend":
        from .ray_backend import RayBackend

        return RayBackend
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "BACKENDS",
    "DEFAULT_MAX_RETRIES",
    "THREAD_ENV",
    "TRAINING_PRELOAD",
    "Backend",
    "BackendError",
    "LocalBackend",
    "RayBackend",
    "WorkerDied",
    "at_worker_exit",
    "default_workers",
    "make_backend",
    "using_backend",
    "worker_info",
    "worker_setup",
]
