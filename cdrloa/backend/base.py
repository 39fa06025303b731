"""What every execution backend shares: the ``Backend`` interface and its errors, the worker
processes' thread environment and exit hooks, and the argument checks. ``cdrloa.backend``
(the package) is the public face: ``make_backend``, ``using_backend`` and these names."""

from __future__ import annotations

import atexit
import os
import sys
import threading
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future
from contextlib import contextmanager
from typing import Any

BACKENDS = ("local", "ray")
DEFAULT_MAX_RETRIES = 2

# the environment of every worker process: one thread per library, one core per worker
THREAD_ENV = {
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "CDRLOA_TORCH_THREADS": "1",
}


# what the workers of the training commands (reproduce, sweep) import before their first task
TRAINING_PRELOAD = ("cdrloa.backend.local", "cdrloa.training.train")


class BackendError(ValueError):
    """A backend that cannot be used as asked (unknown name, bad worker count, Ray missing)."""


class WorkerDied(RuntimeError):
    """A task's worker process died (signal, out of memory) on every one of its attempts."""


_ENV_LOCK = threading.Lock()


@contextmanager
def environment(values: dict[str, str]) -> Iterator[None]:
    """``values`` in this process's environment for the block, then as they were: for starting
    processes that copy it (a spawned worker, a locally started Ray's raylet and its workers)."""
    with _ENV_LOCK:
        saved = {k: os.environ.get(k) for k in values}
        os.environ.update(values)
        try:
            yield
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v


def worker_setup() -> None:
    """What a worker does before each task: the thread environment for anything it starts or
    loads from now on, and one torch thread if torch is loaded (a task importing torch later
    gets one thread from ``OMP_NUM_THREADS``/``CDRLOA_TORCH_THREADS``)."""
    os.environ.update(THREAD_ENV)
    if "torch" in sys.modules:
        from ..util.threads import configure_torch_threads

        configure_torch_threads(1)


_WORKER_EXIT: list[Callable[[], None]] = []


def at_worker_exit(fn: Callable[[], None]) -> None:
    """Call ``fn()`` when this local worker process stops (closing what tasks kept open, such
    as the validator's plants and their extraction directory); once, however often it is
    registered. Outside a local worker: at interpreter exit (``atexit``) instead."""
    if fn not in _WORKER_EXIT:
        _WORKER_EXIT.append(fn)
        atexit.register(fn)


def run_worker_exit() -> None:
    """The ``at_worker_exit`` functions, last registered first; each failure is ignored."""
    while _WORKER_EXIT:
        fn = _WORKER_EXIT.pop()
        atexit.unregister(fn)
        try:
            fn()
        except Exception:  # noqa: BLE001 - a worker that stops must not fail on cleanup
            pass


def worker_info(load_torch: bool = False, modules: Sequence[str] = ()) -> dict:
    """Where a task runs: pid, host, niceness, the thread environment, which of ``modules``
    were imported before this task, and (if loaded) torch's thread counts.
    ``backend.map(worker_info, ...)`` shows what the workers see."""
    import socket

    info: dict[str, Any] = {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "niceness": os.getpriority(os.PRIO_PROCESS, 0),
        "env": {k: os.environ.get(k) for k in THREAD_ENV},
        "loaded": [m for m in modules if m in sys.modules],
    }
    if load_torch:
        import torch  # noqa: F401
    if "torch" in sys.modules:
        torch = sys.modules["torch"]
        worker_setup()  # as before a task: torch is loaded now
        info["torch_threads"] = torch.get_num_threads()
        info["torch_interop_threads"] = torch.get_num_interop_threads()
    return info


def check_workers(workers: int | None, flag: str = "--workers") -> int | None:
    if workers is not None and (
        isinstance(workers, bool) or not isinstance(workers, int) or workers < 1
    ):
        raise BackendError(f"{flag} = {workers!r} must be a positive integer")
    return workers


def default_workers() -> int:
    """One worker per core this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


class Backend(ABC):
    """Runs independent picklable calls somewhere; results come back in input order."""

    name: str
    workers: int | None  # tasks running at once (None: as many as the cluster has CPUs)

    @abstractmethod
    def submit(self, fn: Callable, /, *args: Any, **kwargs: Any) -> Future:
        """Schedule ``fn(*args, **kwargs)``; its ``Future`` holds the result or the exception
        ``fn`` raised (``WorkerDied`` after ``max_retries`` worker deaths)."""

    def map(
        self,
        fn: Callable,
        *iterables: Iterable,
        return_exceptions: bool = False,
        on_result: Callable[[int, Any], None] | None = None,
    ) -> list:
        """``[fn(*args) for args in zip(*iterables)]``, run on the backend's workers.

        Every task runs to its end, also after another failed; then the first failure in input
        order is raised, or with ``return_exceptions=True`` each failure is returned in its
        task's place. ``on_result(index, result_or_exception)`` is called in this thread as
        each task finishes (in completion order), e.g. for a progress bar."""
        futures = [self.submit(fn, *args) for args in zip(*iterables, strict=True)]
        return _gather(futures, return_exceptions, on_result)

    @abstractmethod
    def close(self) -> None:
        """Stop the workers (waiting for running tasks); the backend cannot be used after."""

    def __enter__(self) -> Backend:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}(workers={self.workers})"


def _gather(futures: list[Future], return_exceptions: bool, on_result) -> list:
    from concurrent.futures import FIRST_COMPLETED, wait

    index = {f: i for i, f in enumerate(futures)}
    results: list[Any] = [None] * len(futures)
    errors: dict[int, BaseException] = {}
    pending = set(futures)
    while pending:
        done, pending = wait(pending, return_when=FIRST_COMPLETED)
        for future in sorted(done, key=index.__getitem__):
            i = index[future]
            exc = future.exception()
            if exc is not None:
                errors[i] = exc
            else:
                results[i] = future.result()
            if on_result is not None:
                on_result(i, exc if exc is not None else results[i])
    if errors and not return_exceptions:
        raise errors[min(errors)]
    for i, exc in errors.items():
        results[i] = exc
    return results


def check_preload(preload: Sequence[str] | None) -> tuple[str, ...]:
    """``preload`` as a tuple of module names (default ``TRAINING_PRELOAD``)."""
    if preload is None:
        return TRAINING_PRELOAD
    if isinstance(preload, str) or not all(
        isinstance(m, str) and m and all(p.isidentifier() for p in m.split(".")) for m in preload
    ):
        raise BackendError(f"preload = {preload!r} must be a sequence of module names")
    return tuple(preload)
