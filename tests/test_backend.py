"""Execution backends: the local process pool and Ray give the same results in the same order
as one process, workers run one thread each, and a worker that dies costs only its own task,
which runs again. Ray is started here on this machine (``num_cpus=2``) for the module."""

from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cdrloa.backend import (
    BackendError,
    LocalBackend,
    WorkerDied,
    make_backend,
    using_backend,
    worker_info,
)
from cdrloa.export import export
from cdrloa.validate.command import (
    WORKER_PRELOAD,
    chunk_size,
    chunks,
    pack,
    unpack,
    validate,
)

RELATIVE_RUN = Path(__file__).resolve().parent / "data" / "runs" / "relative"
ONE_THREAD = {
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "CDRLOA_TORCH_THREADS": "1",
}


@pytest.fixture(scope="module")
def local():
    with LocalBackend(2) as backend:
        yield backend


def _kill_myself_once(marker: str) -> str:
    """Dies by SIGKILL the first time (``marker`` does not exist yet), then succeeds."""
    path = Path(marker)
    if not path.exists():
        path.write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)
    return f"survived in {os.getpid()}"


def _always_die(_: int) -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def _slow_square(x: int) -> int:
    time.sleep(0.05 * (x % 3))
    return x * x


def _fail_on_two(x: int) -> int:
    if x == 2:
        raise KeyError(f"no {x}")
    return x


# --- the local pool ------------------------------------------------------------------------------


def test_local_results_come_in_input_order_with_one_thread_per_worker(local):
    environ = dict(os.environ)
    assert local.map(_slow_square, range(10)) == [x * x for x in range(10)]
    infos = local.map(worker_info, [True, True, True, True])
    assert {i["pid"] for i in infos} <= set(local.pids) and os.getpid() not in local.pids
    for info in infos:
        assert info["env"] == ONE_THREAD
        assert info["torch_threads"] == 1 and info["torch_interop_threads"] == 1
    assert dict(os.environ) == environ  # set for the workers only


def test_local_errors_are_the_tasks_own_and_every_task_runs(local):
    assert local.map(_fail_on_two, range(4), return_exceptions=True)[:2] == [0, 1]
    seen = []
    with pytest.raises(KeyError, match="no 2") as info:
        local.map(_fail_on_two, range(5), on_result=lambda i, r: seen.append(i))
    assert sorted(seen) == [0, 1, 2, 3, 4]  # the others finished first
    assert "_fail_on_two" in info.value.remote_traceback


@pytest.mark.slow
def test_a_killed_local_worker_costs_only_its_task_which_runs_again(local, tmp_path):
    markers = [str(tmp_path / f"m{i}") for i in range(3)]
    started = len(local.pids)
    results = local.map(_kill_myself_once, markers)
    assert all(r.startswith("survived in ") for r in results)
    killed = {int(Path(m).read_text()) for m in markers}
    assert len(killed) == 3 and killed <= set(local.pids[: started + 3])  # fresh ones, lazily
    assert local.map(_always_die, [0], return_exceptions=True)[0].__class__ is WorkerDied


def test_a_backend_handed_to_a_command_is_left_open_and_one_it_made_is_closed():
    with LocalBackend(1) as given:
        with using_backend(given) as backend:
            assert backend is given
        assert given.map(abs, [-3]) == [3]  # still open: its maker closes it
    with using_backend("local", 1) as made:
        assert made.map(abs, [-2]) == [2]
    with pytest.raises(RuntimeError):
        made.map(abs, [-1])


def test_unpicklable_work_and_bad_backends_are_refused():
    with LocalBackend(1) as backend:
        with pytest.raises(TypeError, match="pass module-level functions and plain data"):
            backend.submit(lambda: 1)
    with pytest.raises(BackendError, match="must be one of local, ray"):
        make_backend("dask")
    with pytest.raises(BackendError, match="positive integer"):
        make_backend("local", 0)
    for bad in ("cdrloa.training.train", ["cdrloa..train"], [3]):
        with pytest.raises(BackendError, match=r"preload = .* must be a sequence of module names"):
            make_backend("local", 1, preload=bad)


PRELOAD_PROBE = """
import json, sys
from cdrloa.backend import make_backend, worker_info
asked, other = "cdrloa.validate.closed_loop", "cdrloa.training.train"
with make_backend(sys.argv[1], 1, preload=("cdrloa.backend.local", asked)) as backend:
    print(json.dumps(backend.map(worker_info, [False], [(asked, other)])[0]["loaded"]))
"""


def test_local_workers_import_the_preload_asked_for_before_their_first_task(tmp_path):
    """In a fresh process (its forkserver is started by this backend): the validator's modules
    are there before the first task, torch (the training preload) is not."""
    done = subprocess.run(
        [sys.executable, "-c", PRELOAD_PROBE, "local"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads(done.stdout.strip().splitlines()[-1]) == ["cdrloa.validate.closed_loop"]


def test_the_validators_preload_starts_no_thread_and_loads_neither_torch_nor_onnxruntime():
    """What the forkserver imports must be safe to fork from: no thread (onnxruntime starts
    one at import), and light (no torch)."""
    code = (
        "import os, sys\n"
        + "".join(f"import {m}\n" for m in WORKER_PRELOAD)
        + "print(len(os.listdir('/proc/self/task')), 'torch' in sys.modules, "
        "'onnxruntime' in sys.modules)"
    )
    env = {**os.environ, **ONE_THREAD}
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    )
    assert done.stdout.split() == ["1", "False", "False"]


# --- Ray against the local pool ---------------------------------------------------------------


@pytest.mark.slow
def test_ray_gives_the_local_results_with_the_same_thread_hygiene(ray_started, local):
    with make_backend("ray", 2) as ray_backend:
        assert ray_backend.map(_slow_square, range(10)) == local.map(_slow_square, range(10))
        errors = ray_backend.map(_fail_on_two, range(4), return_exceptions=True)
        assert isinstance(errors[2], KeyError) and errors[:2] == [0, 1]
        for info in ray_backend.map(worker_info, [True, True]):
            assert info["env"] == ONE_THREAD and info["torch_threads"] == 1
            # not Ray's default nice 15: the workers are the job, as the local pool's are
            assert info["niceness"] == os.getpriority(os.PRIO_PROCESS, 0)
    assert ray_started.is_initialized()  # someone else's Ray is left running


@pytest.mark.slow
def test_ray_workers_import_the_preload_before_the_backend_returns(ray_started):
    from cdrloa.backend.ray_backend import RayBackend

    with RayBackend(2, preload=("colorsys", "cdrloa.world.sets")) as backend:
        assert backend.warmed and os.getpid() not in backend.warmed
        assert backend.map(_slow_square, [3]) == [9]
    with pytest.raises(ModuleNotFoundError, match="no_such_module"):
        RayBackend(2, preload=("no_such_module",))


TUNE_PROBE = """
import sys
from cdrloa.backend import make_backend
with make_backend("ray", 1, tune=True) as backend:
    print("ray.tune" in sys.modules, backend.warmed, backend.map(abs, [-4]))
"""


@pytest.mark.slow
def test_a_backend_for_tune_grids_imports_ray_tune_and_warms_no_task_worker(tmp_path):
    """Tune's trials run in processes of their own: warming task workers would only cost time;
    ``ray.tune`` is what this process needs. In a fresh process, which starts its own Ray."""
    done = subprocess.run(
        [sys.executable, "-c", TUNE_PROBE],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip().splitlines()[-1] == "True [] [4]"


TRIAL_PROBE = """
import json, os, sys, tempfile, time
from cdrloa.backend import make_backend

def started(pid):  # seconds since boot at which process pid started
    ticks = int(open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[19])
    return ticks / os.sysconf("SC_CLK_TCK")

def trial(i):
    keys = ("OMP_NUM_THREADS", "CDRLOA_TORCH_THREADS", "PL_DISABLE_FORK")
    return {"loaded": all(m in sys.modules for m in ("torch", "cdrloa.training.train", "ray.tune")),
            "env": [os.environ.get(k) for k in keys], "started": started(os.getpid())}

if __name__ == "__main__":
    with make_backend("ray", 2, tune=True) as backend:
        called = time.clock_gettime(time.CLOCK_BOOTTIME)
        results = backend.tune_map(trial, [0, 1], storage_path=tempfile.mkdtemp())
    print(json.dumps([dict(r, before=r["started"] < called) for r in results]))
"""


@pytest.fixture(scope="module")
def tune_probe(tmp_path_factory) -> list[dict]:
    """The trials of a Ray the backend starts, as they saw their worker."""
    tmp_path = tmp_path_factory.mktemp("tune-probe")
    script = tmp_path / "probe.py"  # a file: Tune pickles the trial function by reference
    script.write_text(TRIAL_PROBE)
    done = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, cwd=tmp_path, timeout=300
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_tune_trials_run_in_workers_ray_started_with_the_training_code_imported(tune_probe):
    """A Ray the backend starts: its workers start with the command's code imported and the
    thread environment, so a trial imports no torch of its own (~4 s, measured), whichever
    worker Ray runs it in."""
    assert len(tune_probe) == 2
    for trial in tune_probe:
        assert trial["loaded"] and trial["env"] == ["1", "1", "1"]


@pytest.mark.slow
@pytest.mark.timing
def test_tune_trials_run_in_the_prestarted_workers(tune_probe):
    """...and Ray Tune's trials run in the workers prestarted with the backend rather than in
    processes started on demand. Where a trial runs is Ray's choice and timing: on a loaded
    machine it starts workers of its own before the prestarted ones have registered (seen on a
    2-core machine shared with a training run), so this is a timing test, outside make test's
    gate (issue 27 item 18)."""
    prestarted = sum(trial["before"] for trial in tune_probe)
    assert prestarted >= 1, "no trial ran in a worker started before tune_map was called"


def _meet(item: tuple[str, int]) -> int:
    """Waits until ``n`` tasks (this one too) have started in ``folder``: with as many tasks
    in flight, every worker is up once it returns."""
    folder, n = item
    Path(folder, f"{os.getpid()}-{time.time_ns()}").touch()
    deadline = time.time() + 60
    while len(os.listdir(folder)) < n:
        if time.time() > deadline:
            raise TimeoutError(f"{n} tasks never ran at once")
        time.sleep(0.02)
    return os.getpid()


def _timed_nap(_: int) -> tuple[float, float]:
    start = time.time()
    time.sleep(0.2)
    return start, time.time()


def _most_at_once(spans: list[tuple[float, float]]) -> int:
    return max(sum(s <= t < e for s, e in spans) for t, _ in spans)


@pytest.mark.slow
def test_ray_runs_at_most_workers_tasks_at_once_on_a_larger_cluster_too(ray_started, tmp_path):
    """One worker on the 2-CPU cluster: one task at a time (the submission window); two
    workers: two at a time (Ray's own limit, with the next tasks queued behind them)."""
    for workers in (1, 2):
        with make_backend("ray", workers) as backend:
            folder = tmp_path / str(workers)
            folder.mkdir()
            pids = backend.map(_meet, [(str(folder), workers)] * workers)
            assert len(set(pids)) == workers  # _meet: `workers` tasks did run at once
            # never more than `workers` at once; fewer is a loaded machine's timing, not a
            # fault, so the limit is asserted, not that the naps overlapped (issue 27 item 18)
            assert 1 <= _most_at_once(backend.map(_timed_nap, range(6))) <= workers


def _square_trial(item: tuple[int, str]) -> dict:
    x, marker = item
    with open(marker, "a") as f:  # one line per run of this trial
        f.write(f"{x}\n")
    return {"square": x * x}


@pytest.mark.slow
def test_tune_map_runs_the_grid_once_and_logs_csv_and_json_not_tensorboard(ray_started, tmp_path):
    """Tune's TensorBoardX logger is off (it imported torch into the driver, ~1.6 s before the
    first trial); what Tune reads back (CSV, JSON) is still written, and a rerun restores."""
    items = [(x, str(tmp_path / f"ran{x}")) for x in range(3)]
    names = [f"t{x}" for x in range(3)]
    with make_backend("ray", 2) as backend:
        first = backend.tune_map(
            _square_trial, items, storage_path=tmp_path / "tune", trial_names=names
        )
        again = backend.tune_map(
            _square_trial, items, storage_path=tmp_path / "tune", trial_names=names
        )
    assert [r["square"] for r in first] == [0, 1, 4] == [r["square"] for r in again]
    assert [(tmp_path / f"ran{x}").read_text() for x in range(3)] == ["0\n", "1\n", "2\n"]
    (grid,) = (tmp_path / "tune").glob("grid-*")
    for name in names:
        trial = grid / name
        assert (trial / "progress.csv").is_file() and (trial / "result.json").is_file(), name
        assert not list(trial.glob("events.out.tfevents*")), name


def _run_files(run: Path) -> dict[str, object]:
    summary = json.loads((run / "summary.json").read_text())
    for key in ("wall_seconds_this_session", "env_steps_per_second"):
        summary.pop(key)
    files = {n: (run / n).read_bytes() for n in ("metrics.csv", "evaluations.csv", "config.toml")}
    return {**files, "summary": summary}


@pytest.mark.slow
def test_a_reproduction_on_ray_equals_the_local_pool_file_for_file(ray_started, tmp_path):
    """A reproduction subset (two experiments, two seeds, a tiny budget) by ``run_all``."""
    from cdrloa.experiments.reproduce import experiments, run_all

    exps = [e for e in experiments(calm_episodes=10) if not e.disturbance][:2]
    run_all(tmp_path / "local", exps, [0, 1], workers=2, learners=1)
    run_all(tmp_path / "ray", exps, [0, 1], workers=2, backend="ray", learners=1)
    for e in exps:
        for seed in (0, 1):
            run = Path("runs") / e.name / f"seed{seed}"
            local_files = _run_files(tmp_path / "local" / run)
            # header + episodes 10 and 20 (trained on: no policy is verified in 10 episodes)
            assert local_files["evaluations.csv"].count(b"\n") == 3
            assert _run_files(tmp_path / "ray" / run) == local_files, run


@pytest.fixture(scope="module")
def relative_onnx(tmp_path_factory) -> Path:
    return export(
        RELATIVE_RUN, tmp_path_factory.mktemp("onnx"), c_code=False, fmu_versions=()
    ).onnx_path


def test_chunks_are_whole_batches():
    assert chunk_size(4000, 2, 128, None) == 512
    assert chunk_size(100, 2, 128, None) == 128
    assert chunk_size(100, 2, 16, 20) == 32
    # 4000 episodes = 31.25 batches on 2 workers: 7 chunks of 4 batches and one of 3.25, so
    # the workers get 16 and 15.25 batches, as even as whole batches can be
    pieces = chunks([("nominal", "nominal", list(range(4000)), None)], 512)
    assert [len(p[2]) for p in pieces] == [512] * 7 + [416]
    assert all(p[1] % 128 == 0 for p in pieces) and sum(len(p[2]) for p in pieces) == 4000


def test_packed_traces_come_back_field_for_field():
    from cdrloa.cosim.trace import EpisodeTrace

    rng = np.random.default_rng(0)

    def trace(steps: int, order: str = "gauss-seidel") -> EpisodeTrace:
        n = steps + 1
        return EpisodeTrace(
            rng.normal(size=(n, 6)),
            rng.integers(0, 9, steps),
            rng.normal(size=(steps, 2)),
            rng.random(n) < 0.5,
            rng.random(n) < 0.5,
            rng.random(n),
            rng.random(n),
            order,
        )

    same = [trace(5), trace(5, "jacobi"), trace(5)]
    packed = pack(same)
    assert not isinstance(packed, list)
    back = unpack(pickle.loads(pickle.dumps(packed)))
    assert len(back) == 3 and [t.order for t in back] == ["gauss-seidel", "jacobi", "gauss-seidel"]
    for a, b in zip(back, same, strict=True):
        for name in (
            "states",
            "actions",
            "taus",
            "collided",
            "reached",
            "min_clearance",
            "distance_to_goal",
        ):
            x, y = getattr(a, name), getattr(b, name)
            assert x.dtype == y.dtype and np.array_equal(x, y), name
    mixed = [trace(5), trace(3)]  # an episode that ended early: sent as it is
    assert pack(mixed) is mixed and unpack(mixed) is mixed and pack([]) == []


def test_local_workers_close_their_plants_and_leave_no_extraction_behind(relative_onnx, vessel_fmu):
    import tempfile

    with LocalBackend(2) as backend:
        outcome = validate(
            policy=relative_onnx,
            fmu=vessel_fmu,
            scenarios="random:40:3",
            figures=False,
            backend=backend,
            chunk_episodes=16,
            batch_size=16,
        )
        assert len(outcome.results[0].episodes) == 40 and len(backend.pids) == 2
        during = [
            list(Path(tempfile.gettempdir()).glob(f"cdrloa-fmu-{pid}-*")) for pid in backend.pids
        ]
    # One extraction per worker for all its plants; which worker gets the three chunks is the
    # scheduler's business (a slow-starting worker may get none, and then opens nothing).
    assert all(len(d) <= 1 for d in during) and any(during)
    assert not any(d.exists() for dirs in during for d in dirs)


def test_the_workers_draw_the_scenarios_of_their_chunks(relative_onnx, vessel_fmu):
    from cdrloa.validate.runner import HELD_OUT_RANDOM
    from cdrloa.world.sets import drawn_scenario, random_set

    drawn_scenario.cache_clear()
    with LocalBackend(2) as backend:
        outcome = validate(
            policy=relative_onnx,
            fmu=vessel_fmu,
            scenarios="random:20:8",
            families=["random"],
            seed=4,
            figures=False,
            backend=backend,
            chunk_episodes=8,
            batch_size=8,
        )
    assert drawn_scenario.cache_info().misses == 0  # none drawn here, the held-out family's neither
    nominal, held_out = outcome.results
    assert nominal.scenarios == random_set(20, seed=8)  # the ones the workers drew
    assert [e.scenario for e in nominal.episodes] == [f"random-8-{i}" for i in range(20)]
    assert held_out.family == "random" and held_out.scenarios == random_set(HELD_OUT_RANDOM, seed=5)


def test_bad_scenarios_and_families_are_refused_before_a_worker_starts(relative_onnx, vessel_fmu):
    from cdrloa.world.scenario import ScenarioError

    common = dict(policy=relative_onnx, fmu=vessel_fmu, figures=False)
    with LocalBackend(2) as backend:
        with pytest.raises(ScenarioError, match="N must be in 1..1e6"):
            validate(scenarios="random:0:1", backend=backend, **common)
        with pytest.raises(ScenarioError, match="expected random:N"):
            validate(scenarios="random:many", backend=backend, **common)
        with pytest.raises(ValueError, match=r"unknown families \['wind'\]"):
            validate(scenarios="random:4:1", families=("wind",), backend=backend, **common)
        assert backend.pids == []


@pytest.mark.slow
def test_validation_on_workers_is_the_one_process_run(
    ray_started, relative_onnx, vessel_fmu, tmp_path
):
    """Chunks of 16 episodes split every run (noise and start draws seeded by the global
    episode index): the same episodes.csv and summary.json numbers as one process."""
    common = dict(
        policy=relative_onnx,
        fmu=vessel_fmu,
        scenarios="random:40:3",
        disturbance="on",
        families=("start", "noise"),
        figures=False,
        batch_size=16,
    )
    reports = {}
    for name, extra in (
        ("one", {}),
        ("local", dict(backend="local", workers=2)),
        ("ray", dict(backend="ray", workers=2)),
    ):
        chunks = {} if name == "one" else {"chunk_episodes": 16}
        outcome = validate(report=tmp_path / name, **common, **extra, **chunks)
        summary = json.loads((tmp_path / name / "summary.json").read_text())
        summary.pop("seconds")
        summary.pop("workers")  # how it ran, not what it found
        reports[name] = (summary, (tmp_path / name / "episodes.csv").read_text(), outcome)
    one = reports["one"]
    assert [r["episodes"] for r in one[0]["runs"]] == [40, 80, 80]
    for name in ("local", "ray"):
        assert reports[name][0] == one[0], name
        assert reports[name][1] == one[1], name
        for got, want in zip(reports[name][2].results, one[2].results, strict=True):
            for a, b in zip(got.traces, want.traces, strict=True):
                assert (a.states == b.states).all() and (a.actions == b.actions).all()
