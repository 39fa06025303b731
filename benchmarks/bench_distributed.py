"""Execution backends, measured side by side in one run: the same jobs on 1 and 2 workers, on
the local process pool and on Ray (started on this machine, ``num_cpus`` = workers):

1. an 8-trial sweep (``paper`` base, 2 learning rates × 2 discount factors × 2 seeds, 150
   episodes per trial, half the paper's budget, a trial shorter than any a user's sweep runs;
   fresh output directories, so every trial trains) — ``run_sweep``, on Ray as a Ray Tune grid.
   Ray Tune costs some seconds per command that the local pool does not (Tune starts, and its
   trials run in processes of their own that import Ray Tune, torch and cdrloa with their
   first trial: Ray gives an actor a fresh process, so they cannot be warmed beforehand), a
   share that shrinks as trials grow; ``--episodes`` sets the trials' length;
2. a 4000-episode closed-loop validation (held-out random scenarios, relative-mode committed
   policy exported to ONNX, disturbance on, figures off) — ``validate(backend=..., workers=...)``,
   and the same in this one process for reference;
3. the machine's ceiling for that work, no backend at all: the validation's stepping (policy,
   observation, plants) for 2000 episodes in two independent processes at once, against one
   process stepping them twice in a row. No backend can beat that ratio here.

Each backend row gets a backend of its own, started just before it as the command would start
it, and that start is timed on its own and reported beside: for Ray, ``ray.init`` and its
task workers importing the command's preload (``RayBackend(preload=...)``), or for the sweep
``ray.tune`` imported meanwhile (``RayBackend(tune=True)``); for the local
pool, a fresh forkserver that imports the command's preload (the training code for the sweep,
torch included; the validator's code for the validation) and forks one worker. Inside each
row's time is everything else a user waits for: starting the workers (forked from that
forkserver; Ray Tune's trial processes), each importing what else it needs, drawing the
scenarios of its chunks and opening its own plants and onnxruntime session, the tasks, Ray
Tune's start, collecting the results, and the metrics.

Targets: ≥ 1.8× from 2 workers; Ray's overhead ≤ 10 % of the local pool's time. Results are
checked identical across backends and worker counts.
Run: `python benchmarks/bench_distributed.py --repeats 4` (about 20 minutes on a quiet
machine: 2 interleaved rounds of the sweep rows, 4 of the others; `--sweep-repeats 1` saves
about 8). Other jobs on the machine
make it slower and its ratios lower; on Linux a job in another session shares the cores by
session (autogroup), not by process, so while one runs this run gets about one core.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from report import update_section  # noqa: E402

# cdrloa is imported inside the functions: a worker process (forkserver, spawn) imports this
# file again, and should find it as light as the `cdrloa` command is.

RUN = Path(__file__).resolve().parent.parent / "results" / "generalisation" / "seed0"
SWEEP = """
name = "bench"
base = "paper"
seeds = 2
episodes = {episodes}
agent.lr = [1e-3, 5e-4]
agent.gamma = [0.95, 0.9]
"""
SCENARIOS = "random:{n}:5"


# --- backends, started as the commands start them -----------------------------------------------


def start_ray(workers: int, preload: tuple[str, ...], tune: bool) -> float:
    """``ray.init`` as ``RayBackend`` calls it, then ``RayBackend`` as the command makes it:
    its task workers importing ``preload`` (validation), or ``ray.tune`` imported (sweep:
    Tune's trial processes are others, which import the training code with their first trial).
    Ray is started here, not by that backend, so that the command's own backend finds it
    running and its tasks carry the same per-task runtime environment as the warm-up's: Ray
    gives tasks of another runtime environment other worker processes."""
    from cdrloa.backend import THREAD_ENV
    from cdrloa.backend.ray_backend import RayBackend, import_ray

    ray = import_ray()  # on 127.0.0.1 only, workers at nice 0

    t0 = time.perf_counter()
    ray.init(num_cpus=workers, include_dashboard=False, logging_level="warning",
             runtime_env={"env_vars": dict(THREAD_ENV)})  # fmt: skip
    RayBackend(workers, preload=preload, tune=tune)  # leaves this Ray running
    return time.perf_counter() - t0


def stop_ray() -> None:
    import ray

    ray.shutdown()


def start_local(preload: tuple[str, ...]) -> float:
    """A fresh forkserver importing ``preload`` (as the first local backend of a fresh process
    starts it), up and forking: the seconds until its first worker ran."""
    from cdrloa.backend.local import LocalBackend

    stop_forkserver()
    t0 = time.perf_counter()
    with LocalBackend(1, preload=preload) as backend:
        backend.map(abs, [0])
    return time.perf_counter() - t0


def stop_forkserver() -> None:
    """Ends this process's forkserver, so that the next local backend starts one with its own
    preload (multiprocessing keeps one per process; ``_stop`` is what CPython's tests use)."""
    from multiprocessing import forkserver

    stop = getattr(forkserver._forkserver, "_stop", None)
    if stop is None:  # pragma: no cover - another Python: the first preload stays
        print("note: cannot restart the forkserver; local rows share the first one's preload")
        return
    stop()


def start_backend(backend: str, workers: int, job: str, preload: tuple[str, ...]) -> float:
    if backend == "ray":
        return start_ray(workers, preload, tune=job == "sweep")
    return start_local(preload)


def stop_backend(backend: str) -> None:
    if backend == "ray":
        stop_ray()


# --- the jobs ------------------------------------------------------------------------------------


def trial_files(out: Path) -> dict:
    runs = sorted((out / "trials").iterdir())
    return {r.name: (r / "metrics.csv").read_bytes() for r in runs}


def sweep_once(spec: Path, out: Path, backend: str, workers: int) -> tuple[float, dict]:
    from cdrloa.sweep import load_sweep, run_sweep

    t0 = time.perf_counter()
    outcome = run_sweep(load_sweep(spec), out, backend=backend, workers=workers, progress=False)
    seconds = time.perf_counter() - t0
    assert not outcome.failed, [r["error"] for _, r in outcome.failed]
    return seconds, trial_files(out)


def validate_once(onnx: Path, fmu: Path, episodes: int, **backend) -> tuple[float, float, list]:
    """(seconds, this process's CPU seconds, the runs' summaries)."""
    from cdrloa.validate.command import validate

    t0, c0 = time.perf_counter(), time.process_time()
    outcome = validate(policy=onnx, fmu=fmu, scenarios=SCENARIOS.format(n=episodes),
                       disturbance="on", figures=False, **backend)  # fmt: skip
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    return seconds, cpu, [r.summary for r in outcome.results]


def drawing_seconds(episodes: int) -> float:
    """Drawing the validation's scenarios in one process."""
    from cdrloa.validate.scenarios import parse_scenarios

    t0 = time.perf_counter()
    parse_scenarios(SCENARIOS.format(n=episodes))
    return time.perf_counter() - t0


# --- the machine's ceiling -----------------------------------------------------------------------


def _stepper(conn, onnx: str, fmu: str, episodes: int, rounds: int) -> None:
    """A plain process (no backend): opens the validation's loop, steps ``episodes`` held-out
    scenarios once untimed (plants up, caches warm), then on "go" ``rounds`` times, timed."""
    from cdrloa.validate.closed_loop import Conditions, PolicyLoop
    from cdrloa.validate.policies import onnx_policy
    from cdrloa.validate.scenarios import random_set

    loaded = onnx_policy(onnx)
    loop = PolicyLoop(loaded.act, loaded.metadata, fmu, batch_size=128)
    scenarios = random_set(episodes, seed=5)  # the first of the validation's scenarios
    conditions = Conditions(disturbance_gain=1.0)
    loop.run(scenarios[:128], conditions)
    conn.send("ready")
    conn.recv()
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(rounds):
        loop.run(scenarios, conditions)
    conn.send((time.perf_counter() - t0, time.process_time() - c0))
    loop.close()


def stepping(onnx: Path, fmu: Path, episodes: int, processes: int) -> tuple[float, list]:
    """Wall seconds from "go" until ``processes`` processes have each stepped ``episodes``
    episodes (one process: twice, the same work as two), and each one's CPU seconds."""
    from cdrloa.backend import THREAD_ENV

    ctx = multiprocessing.get_context("spawn")
    saved = dict(os.environ)
    os.environ.update(THREAD_ENV)  # as a backend's workers have it
    try:
        pipes, procs = [], []
        for _ in range(processes):
            mine, theirs = ctx.Pipe()
            rounds = 2 if processes == 1 else 1
            proc = ctx.Process(target=_stepper, args=(theirs, str(onnx), str(fmu), episodes,
                                                      rounds))  # fmt: skip
            proc.start()
            pipes.append(mine)
            procs.append(proc)
    finally:
        os.environ.clear()
        os.environ.update(saved)
    for pipe in pipes:
        assert pipe.recv() == "ready"
    t0 = time.perf_counter()
    for pipe in pipes:
        pipe.send("go")
    done = [pipe.recv() for pipe in pipes]
    seconds = time.perf_counter() - t0
    for proc in procs:
        proc.join()
    return seconds, [cpu for _, cpu in done]


# --- the report ------------------------------------------------------------------------------


def _all_times(times: dict) -> str:
    return "; ".join(f"{job} {backend} ×{w}: " + " / ".join(f"{s:.1f}" for s in v)
                     for (job, backend, w), v in times.items())  # fmt: skip


def load() -> str:
    return "/".join(f"{x:.1f}" for x in os.getloadavg())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=150, help="training episodes per trial")
    parser.add_argument("--validation-episodes", type=int, default=4000)
    parser.add_argument(
        "--repeats",
        type=int,
        default=2,
        help="rounds of the validation and ceiling rows; each row's best counts",
    )
    parser.add_argument("--sweep-repeats", type=int, default=2, help="rounds of the sweep rows")
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args()
    from cdrloa.backend import TRAINING_PRELOAD
    from cdrloa.export import export
    from cdrloa.fmu_builder import ensure_fmu
    from cdrloa.validate.command import WORKER_PRELOAD

    preload = {"sweep": TRAINING_PRELOAD, "validation": WORKER_PRELOAD}
    fmu = ensure_fmu()
    n = args.validation_episodes
    half = n // 2
    times: dict[tuple[str, str, int], list[float]] = {}
    starts: dict[tuple[str, str, int], list[float]] = {}
    parent_cpu: dict[tuple[str, int], list[float]] = {}
    ceiling: dict[int, list[float]] = {1: [], 2: []}
    ceiling_cpu: dict[int, list[float]] = {1: [], 2: []}
    drawing: list[float] = []
    loads = [load()]
    with tempfile.TemporaryDirectory(prefix="cdrloa-bench-distributed-") as tmp:
        tmp = Path(tmp)
        spec = tmp / "bench.toml"
        spec.write_text(SWEEP.format(episodes=args.episodes))
        onnx = export(RUN, tmp / "export", c_code=False, fmu_versions=()).onnx_path
        same_validation, same_sweep = True, True
        reference = sweep_reference = None
        rounds = {"sweep": args.sweep_repeats, "validation": args.repeats}
        for repeat in range(max(rounds.values())):  # rows interleave: load hits them alike
            jobs = [job for job, count in rounds.items() if repeat < count]
            if repeat < args.repeats:
                seconds, _, reference_now = validate_once(onnx, fmu, n)
                times.setdefault(("validation", "one process", 1), []).append(seconds)
                reference = reference or reference_now
                drawing.append(drawing_seconds(n))
                for processes in (1, 2):
                    wall, cpus = stepping(onnx, fmu, half, processes)
                    ceiling[processes].append(wall)
                    ceiling_cpu[processes].append(sum(cpus))
                print(f"round {repeat + 1}: validation, one process: {seconds:.1f} s; "
                      f"stepping {2 * half} episodes alone {ceiling[1][-1]:.2f} s, {half} each in "
                      f"two processes at once {ceiling[2][-1]:.2f} s", flush=True)  # fmt: skip
            for workers in (1, 2):
                for backend in ("local", "ray"):
                    for job in jobs:
                        key = (job, backend, workers)
                        starts.setdefault(key, []).append(
                            start_backend(backend, workers, job, preload[job])
                        )
                        try:
                            if job == "sweep":
                                out = tmp / f"sweep-{backend}-{workers}-{repeat}"
                                seconds, files = sweep_once(spec, out, backend, workers)
                                sweep_reference = sweep_reference or files
                                same_sweep &= files == sweep_reference
                            else:
                                seconds, cpu, summaries = validate_once(
                                    onnx, fmu, n, backend=backend, workers=workers
                                )
                                same_validation &= summaries == reference
                                parent_cpu.setdefault((backend, workers), []).append(cpu)
                        finally:
                            stop_backend(backend)
                        times.setdefault(key, []).append(seconds)
                        print(
                            f"round {repeat + 1}: {job}, {backend}, {workers} worker(s): "
                            f"{seconds:.1f} s (start {starts[key][-1]:.1f} s)",
                            flush=True,
                        )
                    loads.append(load())
        stop_forkserver()
    rows = {k: min(v) for k, v in times.items()}  # best of the rounds
    start = {k: min(v) for k, v in starts.items()}
    serial = rows[("validation", "one process", 1)]
    alone, together = min(ceiling[1]), min(ceiling[2])
    draw = min(drawing)

    def ratio(job: str, backend: str) -> float:
        return rows[(job, backend, 1)] / rows[(job, backend, 2)]

    def extra(job: str, workers: int) -> float:
        return rows[(job, "ray", workers)] - rows[(job, "local", workers)]

    def overhead(job: str, workers: int) -> float:
        return rows[(job, "ray", workers)] / rows[(job, "local", workers)] - 1

    # what this process does itself in a validation: merging the chunks the workers measured
    parent = " and ".join(f"{min(parent_cpu[(b, 1)]):.2f} / {min(parent_cpu[(b, 2)]):.2f} s {b}"
                          for b in ("local", "ray"))  # fmt: skip
    lines = [
        "## Execution backends: local pool vs Ray, 1 vs 2 workers "
        "(`python benchmarks/bench_distributed.py`)",
        "",
        f"Sweep: 8 trials (`paper` base, `agent.lr` × `agent.gamma` × 2 seeds, {args.episodes} "
        "episodes each, fresh output directories) with `run_sweep`, on Ray a Ray Tune grid. "
        f"Validation: {n} episodes (`random:{n}:5`, relative-mode committed policy as ONNX, "
        "disturbance on, figures off) with `validate(backend=..., workers=...)`, chunks of whole "
        "128-lane batches. Each backend row has a backend of its own, started just before it "
        "and timed apart (start column): Ray = `ray.init` (`num_cpus` = workers, workers at "
        "nice 0) and, for the validation, its task workers importing the command's preload, "
        "for the sweep `ray.tune` imported meanwhile; local = a "
        "fresh forkserver importing the command's preload (sweep: the training code with torch; "
        "validation: the validator's code) and forking one worker, what a fresh process's first "
        "local backend does. A row's time is the rest of what a user waits for: the workers "
        "starting (forked, or Tune's trial processes), importing the rest, drawing the scenarios "
        "of their chunks and opening their plants and onnxruntime session, Ray Tune starting, "
        "the tasks, the results coming back, and the metrics. "
        f"Ceiling: the validation's stepping for {half} episodes in two independent processes at "
        f"once against one process stepping them twice ({2 * half} episodes), no backend, "
        "processes up and plants open before the clock. One run, side by side: "
        f"{args.sweep_repeats} round(s) of the sweep rows, {args.repeats} of the others, "
        "interleaved; the best of each row counts (other processes share the 2 cores at times; "
        f"all times: {_all_times(times)}; ceiling {' / '.join(f'{s:.2f}' for s in ceiling[1])} "
        f"alone, {' / '.join(f'{s:.2f}' for s in ceiling[2])} two at once). Load average "
        f"(1/5/15 min) at the start and after each pair of rows: {', '.join(loads)}.",
        "",
        "| job | backend | 1 worker s | 2 workers s | speed-up from 2 workers "
        "| backend start s (1 / 2 workers) |",
        "|---|---|---|---|---|---|",
    ]
    for job in ("sweep", "validation"):
        for backend in ("local", "ray"):
            begun = f"{start[(job, backend, 1)]:.1f} / {start[(job, backend, 2)]:.1f}"
            lines.append(
                f"| {job} | {backend} | {rows[(job, backend, 1)]:.1f} | "
                f"{rows[(job, backend, 2)]:.1f} | **{ratio(job, backend):.2f}×** | {begun} |"
            )
    lines += [
        f"| validation | one process (no backend) | {serial:.1f} | – | – | – |",
        f"| validation's stepping, {2 * half} episodes | 1 vs 2 independent processes (no "
        f"backend): the machine's ceiling | {alone:.2f} | {together:.2f} | "
        f"**{alone / together:.2f}×** | – |",
        "",
        f"Speed-up from 2 workers (target ≥ 1.8×): sweep {ratio('sweep', 'local'):.2f}× local, "
        f"{ratio('sweep', 'ray'):.2f}× Ray; validation {ratio('validation', 'local'):.2f}× local, "
        f"{ratio('validation', 'ray'):.2f}× Ray; this machine's ceiling for the validation's "
        f"work {alone / together:.2f}× (CPU seconds of the stepping: "
        f"{min(ceiling_cpu[1]):.2f} alone, {min(ceiling_cpu[2]):.2f} in two processes). "
        f"Drawing the {n} scenarios takes {draw:.2f} s in one process; each scenario has a "
        "stream of its own, so the workers draw those of their chunks and this process draws "
        "none: its CPU time in the validation rows (1 / 2 workers) is "
        f"{parent} (Ray's includes its driver's threads): merging the chunks (the workers measure "
        "their own episodes); while it waits "
        "it sleeps. "
        f"Ray's overhead over the local pool (target ≤ 10 %, backend starts not included): "
        f"sweep {100 * overhead('sweep', 1):+.0f} % (1 worker), "
        f"{100 * overhead('sweep', 2):+.0f} % (2 workers); validation "
        f"{100 * overhead('validation', 1):+.0f} % / {100 * overhead('validation', 2):+.0f} %; "
        f"in seconds {extra('sweep', 1):+.1f} / {extra('sweep', 2):+.1f} and "
        f"{extra('validation', 1):+.1f} / {extra('validation', 2):+.1f}: about constant per "
        "command (Ray Tune starts, and its trials run in processes of their own, which import "
        "torch and cdrloa with their first trial; the local pool's workers fork from a "
        "forkserver that has), so it shrinks as a share with longer jobs. "
        f"Identical results: sweep trials' metrics.csv across backends and worker counts "
        f"{same_sweep}; validation summaries equal to the one-process run {same_validation}.",
    ]
    body = "\n".join(lines)
    print(body)
    if not args.no_write:
        update_section("bench_distributed", body)


if __name__ == "__main__":
    main()
