"""``RayBackend``: the jobs as Ray tasks (one CPU each), and ``tune_map``: jobs as the trials of
a Ray Tune grid (``cdrloa sweep --backend ray``). The only module of cdrloa that imports Ray.

``ray.init()`` is called without an address, so ``RAY_ADDRESS`` (or a cluster started with
``ray start`` on this machine) decides where the tasks run; otherwise a local Ray instance is
started with ``workers`` CPUs (default: all cores), on 127.0.0.1 only (see ``import_ray``).
A Ray that this process had already started (``ray.init(...)`` before) is used as it is and
left running.

Paths handed to tasks must name the same files on every node: on a cluster, put the output
directory on a shared filesystem mounted at the same path everywhere.
"""

from __future__ import annotations

import hashlib
import importlib
import logging
import os
import shutil
import sys
import tempfile
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

from .base import (
    DEFAULT_MAX_RETRIES,
    THREAD_ENV,
    Backend,
    BackendError,
    WorkerDied,
    check_workers,
    environment,
    worker_setup,
)

INSTALL_HINT = "--backend ray needs Ray: pip install 'cdrloa[distributed]' (ray[tune])"
# what a Ray Tune trial's process imports besides the command's preload (the trainable's module)
TUNE_PRELOAD = ("ray.tune", "cdrloa.backend.ray_backend")
# the runtime environment Ray Tune gives every trial actor: PyTorch Lightning's fork switch
TUNE_ACTOR_ENV = {"PL_DISABLE_FORK": "1"}


def import_ray():
    """``ray``; for a Ray started on this machine (no ``RAY_ADDRESS``), first (unless set):

    - ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``: Ray's single-machine mode, whose processes
      listen and talk on 127.0.0.1 only, not on the machine's network address. It is read when
      ray is imported, so it applies only if ray is not imported yet;
    - ``RAY_worker_niceness=0``: Ray starts its workers at nice 15, below every other process,
      so that they never starve its own daemons; here the workers are the job, as the local
      pool's are (measured beside two busy processes: an 8-trial sweep took 560 s on Ray's
      nice-15 workers, 42 s at nice 0 and 38 s on the local pool). Read by the raylet when it
      starts."""
    if not os.environ.get("RAY_ADDRESS"):
        if "ray" not in sys.modules:
            os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
        os.environ.setdefault("RAY_worker_niceness", "0")
    try:
        import ray
    except ImportError as exc:
        raise BackendError(f"{INSTALL_HINT} ({exc})") from None
    return ray


def _job_env() -> dict:
    """The runtime environment of this job's workers on a Ray not started here."""
    return {"env_vars": dict(THREAD_ENV)}


def _tune_actor_defaults() -> dict:
    """Ray Tune's defaults for its trial actors' environment (a dict it copies for each)."""
    from ray.tune.execution import class_cache

    defaults = getattr(class_cache, "DEFAULT_ENV_VARS", None)
    return defaults if isinstance(defaults, dict) else {}


def _trial_actors_without_runtime_env() -> dict:
    """Ray Tune gives each trial actor ``TUNE_ACTOR_ENV`` as its runtime environment, so no
    trial would run in a prestarted worker (see ``RayBackend._init``); a Ray started here has it
    in every worker's environment instead, and this process's Tune stops adding it until the
    backend closes. Anything else Tune adds (AWS or Ray Train variables set here) is left:
    those trials start workers of their own, as before. What was taken out."""
    defaults = _tune_actor_defaults()
    removed = {k: v for k, v in TUNE_ACTOR_ENV.items() if defaults.get(k) == v}
    for key in removed:
        del defaults[key]
    return removed


def _run(fn: Callable, args: tuple, kwargs: dict) -> Any:
    worker_setup()
    return fn(*args, **kwargs)


def _import(modules: Sequence[str]) -> int:
    """A warm-up task: import ``modules`` in this worker process; its pid."""
    for name in modules:
        importlib.import_module(name)
    return os.getpid()


_PROGRESS: dict[str, Callable[[int, dict], None]] = {}  # experiment -> its progress callback


def _loggers() -> list:
    """Tune's CSV and JSON result loggers (its auto loggers are off, see ``tune_map``)."""
    from ray.tune.logger import CSVLoggerCallback, JsonLoggerCallback

    return [CSVLoggerCallback(), JsonLoggerCallback()]


def _progress_callback_class(tune):
    """A ``tune.Callback`` reporting each completed trial to ``_PROGRESS[token]``: it holds only
    the token, so it pickles with the experiment and works again when it is restored. Made on
    first use (ray.tune loads slowly) and kept as a module global, so it pickles by name."""
    cls = globals().get("_TuneProgress")
    if cls is None:

        class _TuneProgress(tune.Callback):
            def __init__(self, token: str):
                self.token = token

            def on_trial_complete(self, iteration, trials, trial, **info):
                report = _PROGRESS.get(self.token)
                if report is not None and trial.last_result:
                    report(trial.config["index"], trial.last_result)

        _TuneProgress.__qualname__ = "_TuneProgress"  # pickled by reference to this global
        globals()["_TuneProgress"] = cls = _TuneProgress
    return cls


class RayBackend(Backend):
    name = "ray"

    def __init__(
        self,
        workers: int | None = None,
        *,
        num_cpus: int | None = None,
        max_retries: int = DEFAULT_MAX_RETRIES,
        preload: Sequence[str] = (),
        tune: bool = False,
    ):
        """``preload``: modules each worker imports before ``__init__`` returns (one warm-up
        task per CPU), so that a command's first tasks do not wait for them: the local
        pool's forkserver does the same before it forks. A Ray started here has its workers
        import them as they start (see ``_init``). ``tune``: this backend runs Ray Tune grids
        (``tune_map``): ``ray.tune`` (~1.6 s to import) is imported in a thread while Ray
        starts, and no warm-up task runs (Ray never gives a trial actor a worker that ran a
        task): the workers a Ray started here prestarts import ``preload`` and
        ``TUNE_PRELOAD`` as they start, and the trials run in them."""
        check_workers(workers)
        check_workers(num_cpus, "num_cpus")
        self.ray = ray = import_ray()
        importer = ThreadPoolExecutor(1, thread_name_prefix="import-ray.tune") if tune else None
        tune_import = importer.submit(importlib.import_module, "ray.tune") if tune else None
        modules = (*preload, *TUNE_PRELOAD) if tune else tuple(preload)
        self.workers, self.max_retries = workers, max_retries
        self._started = self._local = False
        self._tune_defaults: dict = {}  # taken out of Tune's trial environment, put back at close
        options: dict[str, Any] = dict(num_cpus=1, max_retries=max_retries, retry_exceptions=False)
        if not ray.is_initialized():
            self._local = self._init(num_cpus or workers, modules, tune)
            self._started = True
        else:  # someone else's Ray: the thread environment on each task instead
            options["runtime_env"] = _job_env()
        self._remote = ray.remote(_run).options(**options)
        self._closed = False
        if tune_import is not None:
            try:
                tune_import.result()
            except Exception:  # noqa: BLE001 - e.g. an import deadlock with this thread: again
                importlib.import_module("ray.tune")  # here, where a real ImportError raises
            importer.shutdown()
            if self._local:
                self._tune_defaults = _trial_actors_without_runtime_env()
        # no warm-up task for Tune: its trial actors never run in a worker that ran a task
        warm_up = () if tune else tuple(preload)
        self.warmed: list[int] = []  # pids of the workers that imported the preload
        if warm_up:
            warm = [
                self._remote.remote(_import, (warm_up,), {})
                for _ in range(self.workers or self.cluster_cpus)
            ]
            try:
                self.warmed = sorted(set(ray.get(warm)))
            except Exception as exc:  # a module that does not import: its own error
                self.close()
                raise self._unwrap(exc) from None

    def _init(self, cpus: int | None, modules: tuple[str, ...], tune: bool) -> bool:
        """Starts a Ray on this machine, or connects to the cluster of ``RAY_ADDRESS`` or one
        found running here; True for a Ray started here.

        A Ray started here takes the thread environment from this process's environment (its
        raylet starts with a copy, every worker inherits it) rather than from a runtime
        environment, and each of its workers imports ``modules`` as it starts, before it takes
        work: Ray prestarts a worker per CPU when it starts, and gives those only to tasks and
        actors without a runtime environment of their own. So the command's tasks, or Ray
        Tune's trial actors, run in processes that started and imported the command's code
        while this process was still starting. Measured with 8 trivial trials on 2 workers:
        the first trials began 2.7-3.4 s after ``tune_map`` was called, in prestarted workers
        that had just finished importing; in workers Ray started on demand they began after
        2.1-2.4 s and then spent 1.8-2.4 s importing torch and cdrloa. A cluster is not
        started here: the thread environment goes with the job (``runtime_env``), and its
        nodes import what they are told when they start (``RAY_preload_python_modules``)."""
        ray = self.ray
        kwargs: dict[str, Any] = dict(
            include_dashboard=False, configure_logging=True, logging_level="warning"
        )
        if not os.environ.get("RAY_ADDRESS"):
            here = {**THREAD_ENV, **(TUNE_ACTOR_ENV if tune else {})}
            # a _system_config, even one naming no module, is refused by a cluster found on this
            # machine (as num_cpus is): so this start never joins one without the runtime_env
            preload = {"preload_python_modules": list(modules)}
            try:
                with environment(here):
                    ray.init(num_cpus=cpus, _system_config=preload, **kwargs)
                return True
            except (ValueError, RuntimeError) as exc:
                # a cluster found on this machine takes neither: connect to it as it is
                if "existing cluster" not in str(exc):
                    raise
        ray.init(runtime_env=_job_env(), **kwargs)
        return False

    @property
    def cluster_cpus(self) -> int:
        return int(self.ray.cluster_resources().get("CPU", 1))

    def submit(self, fn, /, *args, **kwargs) -> Future:
        ref = self._remote.remote(fn, args, kwargs)
        future: Future = Future()
        future.set_running_or_notify_cancel()

        def settle(ray_future: Future) -> None:
            try:
                future.set_result(ray_future.result())
            except BaseException as exc:  # noqa: BLE001
                future.set_exception(self._unwrap(exc))

        ref.future().add_done_callback(settle)
        return future

    def map(self, fn, *iterables, return_exceptions=False, on_result=None) -> list:
        """As ``Backend.map``, with at most ``workers`` tasks running at once (None: all)."""
        ray = self.ray
        calls = list(zip(*iterables, strict=True))
        window = self._window(len(calls))
        results: list[Any] = [None] * len(calls)
        errors: dict[int, BaseException] = {}
        running: dict[Any, int] = {}
        pending = iter(range(len(calls)))

        def fill() -> None:
            while len(running) < window and (i := next(pending, None)) is not None:
                running[self._remote.remote(fn, calls[i], {})] = i

        try:
            fill()
            while running:
                done, _ = ray.wait(list(running), num_returns=1)
                finished = [(ref, running.pop(ref)) for ref in done]
                fill()  # the freed worker's next task first, then this one's result comes over
                for ref, i in finished:
                    try:
                        results[i] = ray.get(ref)
                    except Exception as exc:
                        errors[i] = self._unwrap(exc)
                    if on_result is not None:
                        on_result(i, errors.get(i, results[i]))
        except BaseException:
            for ref in running:
                ray.cancel(ref, force=True)
            raise
        if errors and not return_exceptions:
            raise errors[min(errors)]
        for i, exc in errors.items():
            results[i] = exc
        return results

    def _window(self, calls: int) -> int:
        """Tasks submitted at once: ``workers``, so that no more run on a larger cluster; twice
        that when the cluster has no more CPUs than ``workers`` (Ray itself then runs at most
        ``workers``), so that a worker's next task is already queued when it finishes one and
        starts without waiting for this process to see the result and submit it."""
        if not self.workers:
            return calls or 1
        return 2 * self.workers if self.cluster_cpus <= self.workers else self.workers

    def _unwrap(self, exc: BaseException) -> BaseException:
        """The task's own exception for an error it raised, ``WorkerDied`` for a worker that
        died on every attempt."""
        from ray import exceptions as rx

        if isinstance(exc, rx.RayTaskError):
            cause = getattr(exc, "cause", None)
            if not isinstance(cause, BaseException):
                return exc
            try:
                cause.remote_traceback = getattr(exc, "traceback_str", str(exc))
            except AttributeError:  # pragma: no cover - an exception type without __dict__
                pass
            return cause
        dead = tuple(
            getattr(rx, n)
            for n in ("WorkerCrashedError", "NodeDiedError", "ActorDiedError", "OutOfMemoryError")
            if hasattr(rx, n)
        )
        if isinstance(exc, dead):
            return WorkerDied(f"{type(exc).__name__}: {exc}")
        return exc

    def tune_map(
        self,
        fn: Callable[[Any], dict],
        items: Sequence[Any],
        *,
        storage_path: str | Path,
        trial_names: Sequence[str] | None = None,
        checkpoint_files: Callable[[Any], Sequence[Path]] | None = None,
        on_result: Callable[[int, Any], None] | None = None,
    ) -> list:
        """``[fn(item) for item in items]`` as the trials of a Ray Tune grid search (one CPU
        each, at most ``workers`` at once), each ``fn`` returning a dict of results.

        The experiment lives in ``storage_path/grid-<hash of the names and the items' reprs>``:
        run again with the same trials, it is restored (finished trials are not run again;
        unfinished ones and those whose worker died are), or, if a trial reported an error (a
        result with a true ``error``), run afresh as ``grid-<hash>-2``, ... . A trial whose
        worker dies is restarted (``max_retries`` times; ``fn`` must resume from what it left on
        disk). An exception ``fn`` raises makes its trial an error: returned in its place, as
        ``return_exceptions=True`` does. ``checkpoint_files(item)``: files reported with the
        trial's result as its Tune checkpoint (copied into the storage path)."""
        os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")  # with verbose=0: no tables, no banner
        # Tune's default loggers include TensorBoardX's, which imports torch into this process
        # (~1.6 s before the first trial starts); the CSV and JSON loggers (what Tune reads back)
        # are added in _fit. The trainings write their own TensorBoard logs in their run dirs.
        os.environ.setdefault("TUNE_DISABLE_AUTO_CALLBACK_LOGGERS", "1")
        from ray import tune

        items = list(items)
        names = list(trial_names or [f"trial{i}" for i in range(len(items))])
        if len(set(names)) != len(names) or len(names) != len(items):
            raise BackendError("tune_map: one distinct trial name per item is needed")
        storage = Path(storage_path).resolve()
        digest = hashlib.sha256(repr((names, items)).encode()).hexdigest()[:10]

        def trainable(config: dict, items=None) -> None:
            worker_setup()
            logging.getLogger("ray.train").setLevel(logging.WARNING)  # a line per checkpoint
            item = items[config["index"]]
            result = fn(item)
            checkpoint = None
            folder = None
            if checkpoint_files is not None:
                folder = Path(tempfile.mkdtemp(prefix="cdrloa-tune-"))
                for path in checkpoint_files(item):
                    if Path(path).is_file():
                        shutil.copy2(path, folder / Path(path).name)
                checkpoint = tune.Checkpoint.from_directory(str(folder))
            try:
                tune.report(dict(result), checkpoint=checkpoint)
            finally:
                if folder is not None:
                    shutil.rmtree(folder, ignore_errors=True)

        runnable = tune.with_resources(tune.with_parameters(trainable, items=items), {"cpu": 1})
        reported: set[int] = set()

        def progress(i: int, metrics: dict) -> None:
            reported.add(i)
            if on_result is not None:
                on_result(i, metrics)

        token = f"{storage}/grid-{digest}"  # the restored experiment's callback finds it too
        _PROGRESS[token] = progress
        try:
            results = self._fit(tune, storage, digest, runnable, names, token)
        finally:
            _PROGRESS.pop(token, None)
        for i, value in enumerate(results):
            if i not in reported and on_result is not None:
                on_result(i, value)
        return results

    def _fit(self, tune, storage: Path, digest: str, runnable, names: list[str], token: str):
        tuner = self._restore(tune, storage, f"grid-{digest}", runnable)
        if tuner is None:
            tuner = tune.Tuner(
                runnable,
                param_space={"index": tune.grid_search(list(range(len(names))))},
                tune_config=tune.TuneConfig(
                    max_concurrent_trials=self.workers,
                    reuse_actors=True,  # one torch import per worker process, not per trial
                    trial_name_creator=lambda t: names[t.config["index"]],
                    trial_dirname_creator=lambda t: names[t.config["index"]],
                ),
                run_config=tune.RunConfig(
                    name=self._fresh_name(storage, f"grid-{digest}"),
                    storage_path=str(storage),
                    failure_config=tune.FailureConfig(max_failures=self.max_retries),
                    callbacks=[_progress_callback_class(tune)(token), *_loggers()],
                    verbose=0,
                ),
            )
        grid = tuner.fit()
        results: list[Any] = [None] * len(names)
        for r in grid:
            i = r.config["index"]
            results[i] = self._unwrap(r.error) if r.error is not None else r.metrics
        for i, value in enumerate(results):
            if value is None:
                results[i] = WorkerDied(f"{names[i]}: Ray Tune returned no result for it")
        return results

    @staticmethod
    def _experiments(storage: Path, prefix: str) -> list[Path]:
        """``prefix``, ``prefix-2``, ... in ``storage``, oldest first."""
        found = []
        for path in storage.glob(f"{prefix}*"):
            tail = path.name[len(prefix) :]
            if path.is_dir() and (tail == "" or (tail[:1] == "-" and tail[1:].isdigit())):
                found.append((int(tail[1:]) if tail else 1, path))
        return [p for _, p in sorted(found)]

    def _fresh_name(self, storage: Path, prefix: str) -> str:
        existing = self._experiments(storage, prefix)
        return prefix if not existing else f"{prefix}-{len(existing) + 1}"

    def _restore(self, tune, storage: Path, prefix: str, runnable):
        """The latest experiment of these trials, restored, unless it holds a trial that
        reported an error (a result with a true ``error``): those are run again, in a new
        experiment (a restored experiment keeps finished trials as they are)."""
        existing = self._experiments(storage, prefix)
        if not existing or not tune.Tuner.can_restore(str(existing[-1])):
            return None
        _progress_callback_class(tune)  # before its pickle in the experiment is loaded
        tuner = tune.Tuner.restore(
            str(existing[-1]), runnable, resume_unfinished=True, resume_errored=True
        )
        previous = tuner.get_results()
        if any((r.metrics or {}).get("error") for r in previous):
            return None
        return tuner

    def close(self) -> None:
        if not self._closed and self._started:
            self.ray.shutdown()
        if self._tune_defaults:
            _tune_actor_defaults().update(self._tune_defaults)
            self._tune_defaults = {}
        self._closed = True
