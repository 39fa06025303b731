"""``LocalBackend``: a pool of worker processes on this machine.

Not ``concurrent.futures.ProcessPoolExecutor``: when one of its workers dies the whole pool is
broken and every other running task is lost. Here each worker has its own pipe, the pool knows
which task each worker runs, and a dead worker costs only its own task, which runs again on a
fresh worker (``max_retries`` times; then its future holds ``WorkerDied``). The other workers
keep running.

Workers are started lazily, up to ``workers`` of them, with ``THREAD_ENV`` in their
environment, and each serves task after task (so per-process caches, such as the validator's
plants and onnxruntime session, are kept between tasks). They are forked from multiprocessing's
*forkserver*: a clean process started once per process (from this one, with ``THREAD_ENV``, by
the first backend that starts a worker) that has imported only the ``preload`` modules of that
backend (default ``TRAINING_PRELOAD``, the training code: torch and gymnasium, which start no
threads; ``cdrloa validate`` asks for the validator's code only, a few tenths of a second
instead of 1-2 s; never onnxruntime, which starts a thread at import that a fork would not
copy), so a worker inherits no FMU instance, session, lock or thread of the caller and starts
in milliseconds instead of importing torch again (~2 s). The forkserver keeps its preload for
the life of this process: a later backend asking for other modules gets workers that import
them with their first task. The first worker of this process waits for the preload (in the
pool's dispatcher thread: the caller goes on meanwhile).
``start_method = "spawn"``: a fresh interpreter per worker instead. Either way a worker imports
the caller's ``__main__`` file again (multiprocessing's rule): the ``cdrloa`` command's is light;
a script that imports torch at its top makes every worker pay for it, so import inside
functions there.

The caller's thread blocks while the workers run (``map`` waits on the futures; the pool's
dispatcher thread sleeps in ``multiprocessing.connection.wait``), so on a machine with as many
cores as workers the caller takes no core from them. A worker that reports a result gets its
next task before the result is unpickled here.
"""

from __future__ import annotations

import atexit
import multiprocessing
import os
import pickle
import select
import signal
import threading
import time
import traceback
import weakref
from collections import deque
from collections.abc import Sequence
from concurrent.futures import CancelledError, Future
from multiprocessing import connection
from typing import Any

from .base import (
    DEFAULT_MAX_RETRIES,
    THREAD_ENV,
    Backend,
    BackendError,
    WorkerDied,
    check_preload,
    default_workers,
    environment,
)
from .base import run_worker_exit as _run_worker_exit
from .base import worker_setup as _worker_setup

_LIVE: weakref.WeakSet = weakref.WeakSet()  # backends to stop at interpreter exit


def _worker_main(conn, owner: int | None = None) -> None:
    """A worker: run pickled calls from the pipe until it closes or says stop (b""), then the
    ``at_worker_exit`` functions (a multiprocessing child ends without running ``atexit``).
    ``owner``: the pid of the process whose pool this worker serves (see ``_watch_owner``)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is for the parent: it stops the pool
    if owner is not None:
        _watch_owner(owner)
    try:
        _serve(conn)
    finally:
        _run_worker_exit()


def _watch_owner(owner: int) -> None:
    """Ends this worker once the process that owns its pool is gone. The pipe closing only
    reaches a worker between tasks, so a worker of a SIGKILLed sweep or validate would run its
    task to the end as an orphan (seconds to hours). A daemon thread waits on a pidfd of the
    owner (Linux 5.3+; else it polls the pid every 0.2 s) and SIGKILLs this worker: an owner
    killed outright gets no say, and a kill is what its other tasks would get from the pool."""

    def watch() -> None:
        try:
            fd = os.pidfd_open(owner)
        except (AttributeError, OSError):  # no pidfd here, or the owner is already gone
            fd = None
        if fd is not None:
            select.select([fd], [], [])  # readable once the owner has ended
        else:
            while True:
                try:
                    os.kill(owner, 0)
                except ProcessLookupError:
                    break
                except PermissionError:
                    pass  # alive, someone else's: cannot be ours after a reuse, keep waiting
                time.sleep(0.2)
        os.kill(os.getpid(), signal.SIGKILL)

    threading.Thread(target=watch, name="cdrloa-owner-watch", daemon=True).start()


def _serve(conn) -> None:
    while True:
        try:
            data = conn.recv_bytes()
        except (EOFError, OSError):  # the parent is gone
            return
        if not data:
            return
        try:
            fn, args, kwargs = pickle.loads(data)
            _worker_setup()
            reply: tuple[bool, Any] = (True, fn(*args, **kwargs))
        except BaseException as exc:  # noqa: BLE001 - every failure goes back to the caller
            reply = (False, _portable(exc))
        try:
            out = pickle.dumps(reply, pickle.HIGHEST_PROTOCOL)
        except Exception as exc:
            what = "result" if reply[0] else f"exception {type(reply[1]).__name__}"
            error = RuntimeError(f"the task's {what} cannot be pickled back: {exc!r}")
            out = pickle.dumps((False, error), pickle.HIGHEST_PROTOCOL)
        try:
            conn.send_bytes(out)
        except (BrokenPipeError, OSError):
            return


def _portable(exc: BaseException) -> BaseException:
    """The exception with its worker-side traceback as text (``remote_traceback``), or a
    RuntimeError naming it if it does not pickle."""
    text = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    try:
        exc.remote_traceback = text  # type: ignore[attr-defined]
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:
        error = RuntimeError(f"{type(exc).__name__}: {exc}")
        error.remote_traceback = text  # type: ignore[attr-defined]
        return error


class _Task:
    __slots__ = ("future", "payload", "label", "attempts", "started")

    def __init__(self, future: Future, payload: bytes, label: str):
        self.future, self.payload, self.label = future, payload, label
        self.attempts = 0  # worker deaths while running it
        self.started = False


class _Worker:
    def __init__(self, ctx, number: int):
        parent, child = ctx.Pipe(duplex=True)
        self.process = ctx.Process(
            target=_worker_main,
            args=(child, os.getpid()),
            name=f"cdrloa-worker-{number}",
            daemon=False,
        )
        with environment(THREAD_ENV):  # spawn copies this process's environment
            self.process.start()
        child.close()
        self.conn = parent
        self.task: _Task | None = None


class LocalBackend(Backend):
    """``workers`` worker processes (default: one per core); see the module docstring."""

    name = "local"

    def __init__(
        self,
        workers: int | None = None,
        *,
        max_retries: int = DEFAULT_MAX_RETRIES,
        start_method: str | None = None,
        preload: Sequence[str] | None = None,
    ):
        if workers is not None and (
            isinstance(workers, bool) or not isinstance(workers, int) or workers < 1
        ):
            raise BackendError(f"workers = {workers!r} must be a positive integer")
        if max_retries < 0:
            raise BackendError(f"max_retries = {max_retries} must be >= 0")
        self.workers = workers or default_workers()
        self.max_retries = max_retries
        if start_method is None:
            methods = multiprocessing.get_all_start_methods()
            start_method = "forkserver" if "forkserver" in methods else "spawn"
        self._ctx = multiprocessing.get_context(start_method)
        self.preload = check_preload(preload)
        if start_method == "forkserver":
            self._ctx.set_forkserver_preload(list(self.preload))  # no effect once it runs
        self._lock = threading.Lock()
        self._pending: deque[_Task] = deque()
        self._pool: list[_Worker] = []
        self._started_workers = 0
        self._closing = False
        self._terminate = False
        self._wake_r, self._wake_w = os.pipe()
        self._thread: threading.Thread | None = None
        self.pids: list[int] = []  # every worker process started, in order (for tests, logs)
        _LIVE.add(self)

    # --- the caller's side ------------------------------------------------------------------

    def submit(self, fn, /, *args, **kwargs) -> Future:
        try:
            payload = pickle.dumps((fn, args, kwargs), pickle.HIGHEST_PROTOCOL)
        except Exception as exc:
            raise TypeError(
                f"cannot send {getattr(fn, '__qualname__', fn)!r} and its arguments to a worker "
                f"process ({exc}); pass module-level functions and plain data (paths, not open "
                "FMUs or onnxruntime sessions)"
            ) from exc
        future: Future = Future()
        task = _Task(future, payload, getattr(fn, "__qualname__", repr(fn)))
        with self._lock:
            if self._closing:
                raise RuntimeError("this LocalBackend is closed")
            self._pending.append(task)
            if self._thread is None:
                self._thread = threading.Thread(
                    target=self._loop, name="cdrloa-local-backend", daemon=True
                )
                self._thread.start()
        self._wake()
        return future

    def close(self, *, terminate: bool = False) -> None:
        """Stop the workers once the submitted tasks are done; ``terminate=True``: now
        (running tasks are killed and their futures cancelled)."""
        with self._lock:
            if self._closing and not terminate:
                thread = self._thread
            else:
                self._closing = True
                self._terminate = self._terminate or terminate
                thread = self._thread
        self._wake()
        if thread is not None and thread is not threading.current_thread():
            thread.join()
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
        self._wake_r = self._wake_w = -1
        _LIVE.discard(self)

    def __exit__(self, exc_type, *exc) -> None:
        self.close(terminate=exc_type is not None)

    # --- the dispatcher thread ----------------------------------------------------------------

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    def _loop(self) -> None:
        try:
            while True:
                with self._lock:
                    if self._terminate:
                        break
                    self._assign()
                    busy = [w for w in self._pool if w.task is not None]
                    if self._closing and not self._pending and not busy:
                        break
                    waitables = [
                        self._wake_r,
                        *(w.conn for w in busy),
                        *(w.process.sentinel for w in self._pool),
                    ]
                ready = set(connection.wait(waitables))
                if self._wake_r in ready:
                    os.read(self._wake_r, 4096)
                with self._lock:
                    for w in list(self._pool):
                        if w not in self._pool:  # reaped meanwhile (by _assign)
                            continue
                        if w.conn in ready:
                            self._receive(w)
                        elif w.process.sentinel in ready:
                            self._reap(w)
        finally:
            self._shutdown()

    def _assign(self) -> None:
        while self._pending:
            idle = next((w for w in self._pool if w.task is None), None)
            if idle is None:
                if len(self._pool) >= self.workers:
                    return
                idle = _Worker(self._ctx, self._started_workers)
                self._started_workers += 1
                self._pool.append(idle)
                self.pids.append(idle.process.pid)
            task = self._pending.popleft()
            if not task.started:
                if not task.future.set_running_or_notify_cancel():
                    continue  # cancelled before it ran
                task.started = True
            try:
                idle.conn.send_bytes(task.payload)
            except OSError:  # that worker just died: the task waits for the next one
                self._pending.appendleft(task)
                self._reap(idle)
                continue
            idle.task = task

    def _receive(self, w: _Worker) -> None:
        if not self._take_result(w, assign_first=True):
            self._reap(w)

    def _take_result(self, w: _Worker, assign_first: bool = False) -> bool:
        """Settle ``w``'s task from its pipe; False if the pipe is closed (``w`` died).
        ``assign_first``: ``w`` (now idle) gets the next pending task before the result is
        unpickled, so it does not wait for that."""
        try:
            data = w.conn.recv_bytes()
        except (EOFError, OSError):
            return False
        task, w.task = w.task, None
        if task is None:
            return True
        if assign_first:
            self._assign()
        try:
            ok, value = pickle.loads(data)
        except Exception as exc:
            ok, value = False, RuntimeError(f"{task.label}: its result cannot be unpickled: {exc}")
        if ok:
            task.future.set_result(value)
        else:
            task.future.set_exception(value)
        return True

    def _reap(self, w: _Worker) -> None:
        """``w`` died (or is dying): its task runs again elsewhere, or fails."""
        if w.task is not None and w.conn.poll():  # it sent the result before it ended
            self._take_result(w)
        w.process.join(timeout=5)
        if w.process.is_alive():  # a closed pipe but a live process: make it certain
            w.process.kill()
            w.process.join()
        code = w.process.exitcode
        self._pool.remove(w)
        w.conn.close()
        task, w.task = w.task, None
        if task is None:
            return
        task.attempts += 1
        if task.attempts <= self.max_retries:
            self._pending.appendleft(task)
            return
        how = f"exit code {code}"
        if code is not None and code < 0:
            try:
                how = f"signal {signal.Signals(-code).name}"
            except ValueError:
                how = f"signal {-code}"
        task.future.set_exception(
            WorkerDied(
                f"{task.label}: its worker process {w.process.pid} died ({how}) on each of its "
                f"{task.attempts} attempts"
            )
        )

    def _shutdown(self) -> None:
        with self._lock:
            pool, self._pool = self._pool, []
            pending, self._pending = list(self._pending), deque()
            self._closing = True
        for task in pending:
            task.future.cancel() or task.future.set_exception(CancelledError())
        for w in pool:
            if self._terminate:
                w.process.terminate()
            else:
                try:
                    w.conn.send_bytes(b"")
                except OSError:
                    pass
        for w in pool:
            w.process.join(timeout=None if not self._terminate else 5)
            if w.process.is_alive():
                w.process.kill()
                w.process.join()
            if w.task is not None and not w.task.future.done():
                w.task.future.set_exception(CancelledError())
            w.conn.close()


@atexit.register
def _stop_all() -> None:
    for backend in list(_LIVE):
        backend.close(terminate=True)
