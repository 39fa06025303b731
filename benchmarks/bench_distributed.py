"""Execution backends, measured side by side in one run: the same jobs on 1 and 2 workers, on
the local process pool and on Ray (started on this machine, ``num_cpus`` = workers):

1. an 8-trial sweep (``paper`` base, 2 learning rates × 2 discount factors × 2 seeds, 150
   episodes per trial, half the paper's budget, a trial shorter than any a user's sweep runs;
   fresh output directories, so every trial trains) — ``run_sweep``, on Ray as a Ray Tune grid.
   Ray Tune costs some seconds per command that the local pool does not (Tune starts; its
   trials run in the workers Ray prestarted, which may still be importing Ray Tune, torch and
   cdrloa when the first trials are due, where the local pool forks its workers from a
   forkserver that imported them before the row), a share that shrinks as trials grow;
   ``--episodes`` sets the trials' length;
2. a 4000-episode closed-loop validation (held-out random scenarios, relative-mode committed
   policy exported to ONNX, disturbance on, figures off) — ``validate(backend=..., workers=...)``,
   and the same in this one process for reference;
3. the machine's ceiling for that work, no backend at all: the validation's stepping (policy,
   observation, plants) for 2000 episodes in two independent processes at once, against one
   process stepping them twice in a row. No backend can beat that ratio here.

Each backend row gets a backend of its own, started just before it as the command would start
it, and that start is timed on its own and reported beside: for Ray, ``RayBackend`` as the
command makes it (Ray started, each of its workers importing the command's preload as it
starts; for the validation, until they have; for the sweep, ``ray.tune`` imported here
meanwhile), and the command is handed that backend; for the local
pool, a fresh forkserver that imports the command's preload (the training code for the sweep,
torch included; the validator's code for the validation) and forks one worker. Inside each
row's time is everything else a user waits for: starting the workers (forked from that
forkserver), each importing what else it needs (on Ray, the rest of the preload), drawing the
scenarios of its chunks and opening its own plants and onnxruntime session, the tasks, Ray
Tune's start, collecting the results, and the metrics.

Targets: ≥ 1.8× from 2 workers; Ray's overhead ≤ 10 % of the local pool's time. Results are
checked identical across backends and worker counts. Each ratio is taken within one round,
where the rows it compares ran back to back (local and Ray next to each other, in an order
reversed every other round), and the median over the rounds counts: this machine's speed
changes by up to 2× within minutes, so rows of different rounds do not compare.
Run: `python benchmarks/bench_distributed.py` (about 20 minutes on a quiet machine: 2 rounds
of the sweep rows, 4 of the others; `--sweep-repeats 1` saves about 8). Other jobs on the
machine make it slower and its ratios lower; on Linux a job in another session shares the cores by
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
from statistics import median

sys.path.insert(0, str(Path(__file__).parent))
from report import update_section  # noqa: E402

# cdrloa is imported inside the functions: a worker process (forkserver, spawn) imports this
# file again, and should find it as light as the `cdrloa` command is.

RUN = Path(__file__).resolve().parent.parent / "research" / "results" / "generalisation" / "seed0"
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


def start_ray(workers: int, preload: tuple[str, ...], tune: bool):
    """``RayBackend`` as the command makes it (Ray started on this machine, its workers
    importing ``preload`` as they start; for the validation it also waits until they have;
    for the sweep ``ray.tune`` imported meanwhile): (the seconds it took, the backend), which
    the command is given and uses as it is."""
    from cdrloa.backend.ray_backend import RayBackend

    t0 = time.perf_counter()
    backend = RayBackend(workers, preload=preload, tune=tune)
    return time.perf_counter() - t0, backend


def start_local(preload: tuple[str, ...]):
    """A fresh forkserver importing ``preload`` (as the first local backend of a fresh process
    starts it), up and forking: (the seconds until its first worker ran, "local"); the
    command makes its own pool, whose workers fork from that forkserver."""
    from cdrloa.backend.local import LocalBackend

    stop_forkserver()
    t0 = time.perf_counter()
    with LocalBackend(1, preload=preload) as backend:
        backend.map(abs, [0])
    return time.perf_counter() - t0, "local"


def stop_forkserver() -> None:
    """Ends this process's forkserver, so that the next local backend starts one with its own
    preload (multiprocessing keeps one per process; ``_stop`` is what CPython's tests use)."""
    from multiprocessing import forkserver

    stop = getattr(forkserver._forkserver, "_stop", None)
    if stop is None:  # pragma: no cover - another Python: the first preload stays
        print("note: cannot restart the forkserver; local rows share the first one's preload")
        return
    stop()


def start_backend(backend: str, workers: int, job: str, preload: tuple[str, ...]):
    """(seconds, what the command is given as its backend)."""
    if backend == "ray":
        return start_ray(workers, preload, tune=job == "sweep")
    return start_local(preload)


def stop_backend(backend) -> None:
    if not isinstance(backend, str):
        backend.close()


# --- the jobs ------------------------------------------------------------------------------------


def trial_files(out: Path) -> dict:
    runs = sorted((out / "trials").iterdir())
    return {r.name: (r / "metrics.csv").read_bytes() for r in runs}


def sweep_once(spec: Path, out: Path, backend: str, workers: int) -> tuple[float, dict]:
    from cdrloa.experiments.sweep import load_sweep, run_sweep

    t0 = time.perf_counter()
    outcome = run_sweep(load_sweep(spec), out, backend=backend, workers=workers, progress=False)
    seconds = time.perf_counter() - t0
    assert not outcome.failed, [r["error"] for _, r in outcome.failed]
    return seconds, trial_files(out)


def validate_once(onnx: Path, fmu: Path, episodes: int, **backend) -> tuple[float, float, list]:
    """(seconds, this process's CPU seconds, the runs' summaries)."""
    from cdrloa.validate.command import validate

    t0, c0 = time.perf_counter(), time.process_time()
    outcome = validate(
        policy=onnx,
        fmu=fmu,
        scenarios=SCENARIOS.format(n=episodes),
        disturbance="on",
        figures=False,
        **backend,
    )
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    return seconds, cpu, [r.summary for r in outcome.results]


def drawing_seconds(episodes: int) -> float:
    """Drawing the validation's scenarios in one process."""
    from cdrloa.world.sets import parse_scenarios

    t0 = time.perf_counter()
    parse_scenarios(SCENARIOS.format(n=episodes))
    return time.perf_counter() - t0


# --- the machine's ceiling -----------------------------------------------------------------------


def _stepper(conn, onnx: str, fmu: str, episodes: int, rounds: int) -> None:
    """A plain process (no backend): opens the validation's loop, steps ``episodes`` held-out
    scenarios once untimed (plants up, caches warm), then on "go" ``rounds`` times, timed."""
    from cdrloa.validate.closed_loop import Conditions, PolicyLoop
    from cdrloa.validate.policies import onnx_policy
    from cdrloa.world.sets import random_set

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
            proc = ctx.Process(
                target=_stepper, args=(theirs, str(onnx), str(fmu), episodes, rounds)
            )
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
    return "; ".join(
        f"{job} {backend} ×{w}: " + " / ".join(f"{s:.1f}" for s in v)
        for (job, backend, w), v in times.items()
    )


def load() -> str:
    return "/".join(f"{x:.1f}" for x in os.getloadavg())


# each round runs a job's rows in this order, reversed in every other round: local and Ray at one
# worker count run next to each other, and a drift of the machine's speed across a round hits
# the two backends alike over two rounds
ROW_ORDER = ((1, "local"), (1, "ray"), (2, "ray"), (2, "local"))


def row_order(repeat: int) -> tuple[tuple[int, str], ...]:
    return ROW_ORDER if repeat % 2 == 0 else ROW_ORDER[::-1]


def paired(times: dict, key_a, key_b) -> list[float]:
    """Per round, row ``key_a`` over row ``key_b`` (rows of the same round)."""
    return [a / b for a, b in zip(times[key_a], times[key_b], strict=True)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=150, help="training episodes per trial")
    parser.add_argument("--validation-episodes", type=int, default=4000)
    parser.add_argument(
        "--repeats",
        type=int,
        default=4,
        help="rounds of the validation and ceiling rows (ratios: the median over rounds)",
    )
    parser.add_argument("--sweep-repeats", type=int, default=2, help="rounds of the sweep rows")
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args()
    from cdrloa.backend import TRAINING_PRELOAD
    from cdrloa.export import export
    from cdrloa.fmi.builder import ensure_fmu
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
        for repeat in range(max(rounds.values())):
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
                print(
                    f"round {repeat + 1}: validation, one process: {seconds:.1f} s; "
                    f"stepping {2 * half} episodes alone {ceiling[1][-1]:.2f} s, {half} each in "
                    f"two processes at once {ceiling[2][-1]:.2f} s",
                    flush=True,
                )
            for job in jobs:
                for workers, backend in row_order(repeat):
                    key = (job, backend, workers)
                    began, given = start_backend(backend, workers, job, preload[job])
                    starts.setdefault(key, []).append(began)
                    try:
                        if job == "sweep":
                            out = tmp / f"sweep-{backend}-{workers}-{repeat}"
                            seconds, files = sweep_once(spec, out, given, workers)
                            sweep_reference = sweep_reference or files
                            same_sweep &= files == sweep_reference
                        else:
                            seconds, cpu, summaries = validate_once(
                                onnx, fmu, n, backend=given, workers=workers
                            )
                            same_validation &= summaries == reference
                            parent_cpu.setdefault((backend, workers), []).append(cpu)
                    finally:
                        stop_backend(given)
                    times.setdefault(key, []).append(seconds)
                    print(
                        f"round {repeat + 1}: {job}, {backend}, {workers} worker(s): "
                        f"{seconds:.1f} s (start {starts[key][-1]:.1f} s)",
                        flush=True,
                    )
                loads.append(load())
        stop_forkserver()
    rows = {k: median(v) for k, v in times.items()}
    start = {k: median(v) for k, v in starts.items()}
    serial = rows[("validation", "one process", 1)]
    ceilings = [a / b for a, b in zip(ceiling[1], ceiling[2], strict=True)]
    draw = median(drawing)
    speedups = {
        (job, backend): paired(times, (job, backend, 1), (job, backend, 2))
        for job in rounds
        for backend in ("local", "ray")
    }
    overheads = {
        (job, w): [r - 1 for r in paired(times, (job, "ray", w), (job, "local", w))]
        for job in rounds
        for w in (1, 2)
    }

    def ratio(job: str, backend: str) -> float:
        return median(speedups[(job, backend)])

    def overhead(job: str, workers: int) -> float:
        return median(overheads[(job, workers)])

    def extra(job: str, workers: int) -> float:
        ray_rows, local_rows = times[(job, "ray", workers)], times[(job, "local", workers)]
        return median(a - b for a, b in zip(ray_rows, local_rows, strict=True))

    def per_round(values: list[float], percent: bool = False) -> str:
        if percent:
            return " / ".join(f"{100 * v:+.0f} %" for v in values)
        return " / ".join(f"{v:.2f}×" for v in values)

    # what this process does itself in a validation: merging the chunks the workers measured
    parent = " and ".join(
        f"{median(parent_cpu[(b, 1)]):.2f} / {median(parent_cpu[(b, 2)]):.2f} s {b}"
        for b in ("local", "ray")
    )
    lines = [
        "## Execution backends: local pool vs Ray, 1 vs 2 workers "
        "(`python benchmarks/bench_distributed.py`)",
        "",
        f"Sweep: 8 trials (`paper` base, `agent.lr` × `agent.gamma` × 2 seeds, {args.episodes} "
        "episodes each, fresh output directories) with `run_sweep`, on Ray a Ray Tune grid. "
        f"Validation: {n} episodes (`random:{n}:5`, relative-mode committed policy as ONNX, "
        "disturbance on, figures off) with `validate(backend=..., workers=...)`, chunks of whole "
        "128-lane batches. Each backend row has a backend of its own, started just before it "
        "and timed apart (start column): Ray = `RayBackend` as the command makes it (Ray "
        "started with `num_cpus` = workers, its workers at nice 0, each importing the command's "
        "preload as it starts; for the validation, until they have; for the sweep, `ray.tune` "
        "imported here meanwhile), handed to the command; local = a "
        "fresh forkserver importing the command's preload (sweep: the training code with torch; "
        "validation: the validator's code) and forking one worker, what a fresh process's first "
        "local backend does. A row's time is the rest of what a user waits for: the workers "
        "starting (forked) and importing the rest (Ray's: finishing the preload), drawing the "
        "scenarios of their chunks and opening their plants and onnxruntime session, Ray Tune "
        "starting, the tasks, the results coming back, and the metrics. "
        f"Ceiling: the validation's stepping for {half} episodes in two independent processes at "
        f"once against one process stepping them twice ({2 * half} episodes), no backend, "
        "processes up and plants open before the clock. One run, side by side: "
        f"{args.sweep_repeats} round(s) of the sweep rows, {args.repeats} of the others. In a "
        "round a job's four rows run back to back, local and Ray at one worker count next to "
        "each other, in the order 1 local, 1 Ray, 2 Ray, 2 local, reversed in every other "
        "round; each ratio is taken within a round (the machine's speed changes by up to 2× "
        "within minutes here, which would move a ratio of rows from different rounds by as "
        "much) and the median over the rounds counts; the table's times are each row's median "
        f"(all times, by round: {_all_times(times)}; ceiling "
        f"{' / '.join(f'{s:.2f}' for s in ceiling[1])} alone, "
        f"{' / '.join(f'{s:.2f}' for s in ceiling[2])} two at once). Load average "
        f"(1/5/15 min) at the start and after each job's rows: {', '.join(loads)}.",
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
        f"backend): the machine's ceiling | {median(ceiling[1]):.2f} | "
        f"{median(ceiling[2]):.2f} | **{median(ceilings):.2f}×** | – |",
        "",
        f"Speed-up from 2 workers (target ≥ 1.8×): sweep {ratio('sweep', 'local'):.2f}× local, "
        f"{ratio('sweep', 'ray'):.2f}× Ray; validation {ratio('validation', 'local'):.2f}× local, "
        f"{ratio('validation', 'ray'):.2f}× Ray (by round: sweep "
        f"{per_round(speedups[('sweep', 'local')])} local, "
        f"{per_round(speedups[('sweep', 'ray')])} Ray; validation "
        f"{per_round(speedups[('validation', 'local')])} local, "
        f"{per_round(speedups[('validation', 'ray')])} Ray); this machine's ceiling for the "
        f"validation's work {median(ceilings):.2f}× (by round {per_round(ceilings)}; CPU "
        f"seconds of the stepping: {median(ceiling_cpu[1]):.2f} alone, "
        f"{median(ceiling_cpu[2]):.2f} in two processes). "
        f"Drawing the {n} scenarios takes {draw:.2f} s in one process; each scenario has a "
        "stream of its own, so the workers draw those of their chunks and this process draws "
        "none: its CPU time in the validation rows (1 / 2 workers) is "
        f"{parent} (Ray's includes its driver's threads): merging the chunks (the workers measure "
        "their own episodes); while it waits "
        "it sleeps. "
        f"Ray's overhead over the local pool (target ≤ 10 %, backend starts not included): "
        f"sweep {100 * overhead('sweep', 1):+.0f} % (1 worker), "
        f"{100 * overhead('sweep', 2):+.0f} % (2 workers); validation "
        f"{100 * overhead('validation', 1):+.0f} % / {100 * overhead('validation', 2):+.0f} % "
        f"(by round: sweep {per_round(overheads[('sweep', 1)], True)} and "
        f"{per_round(overheads[('sweep', 2)], True)}, validation "
        f"{per_round(overheads[('validation', 1)], True)} and "
        f"{per_round(overheads[('validation', 2)], True)}); in seconds (median of the "
        f"rounds) {extra('sweep', 1):+.1f} / {extra('sweep', 2):+.1f} and "
        f"{extra('validation', 1):+.1f} / {extra('validation', 2):+.1f}: about constant per "
        "command (Ray Tune starts, and its first trials wait for Ray's prestarted workers to "
        "finish importing Ray Tune, torch and cdrloa; the local pool's workers fork from a "
        "forkserver that imported them before the row), so it shrinks as a share with longer "
        "jobs. "
        f"Identical results: sweep trials' metrics.csv across backends and worker counts "
        f"{same_sweep}; validation summaries equal to the one-process run {same_validation}.",
    ]
    body = "\n".join(lines)
    print(body)
    if not args.no_write:
        update_section("bench_distributed", body)


if __name__ == "__main__":
    main()
