"""Closed-loop validation cost, measured side by side in one run: 1000 episodes × 50 steps
(held-out random scenarios, relative-mode committed policy, disturbance on, figures off):

1. batched: lanes of vessel plants stepped in lockstep, the observation of all lanes computed
   at once, one batched onnxruntime call per control step (``PolicyLoop``, 256 lanes);
2. one episode at a time with onnxruntime (``PolicyLoop(batch_size=1)``);
3. the co-simulation path: Vessel.fmu + Sensors.fmu + Controller.fmu in our Gauss–Seidel
   master (on a subset, scaled to 1000 episodes);
4. batched on the local backend: ``cdrloa validate --backend local --workers 2`` (workers kept
   from a first, untimed call, so their plants and sessions are open).

Also: the plant alone (the same 50,000 FMU steps, no policy), the floor the loop stands on, in
one process and split over two processes (does the second core help?).
Targets: batched ≤ 1 s, and ≥ 3× faster than one at a time.
Run: `python benchmarks/bench_validate.py`.
"""

from __future__ import annotations

import argparse
import multiprocessing
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from cdrloa.backend import make_backend
from cdrloa.cosim.master import ClosedLoopSystem
from cdrloa.cosim.sensors_fmu import build_sensors_fmu
from cdrloa.export import export
from cdrloa.fmi.builder import ensure_fmu
from cdrloa.plant.vessel import Plant
from cdrloa.validate.closed_loop import Conditions, PolicyLoop
from cdrloa.validate.command import validate
from cdrloa.validate.policies import onnx_policy
from cdrloa.world.sets import random_set

sys.path.insert(0, str(Path(__file__).parent))
from report import update_section  # noqa: E402

RUN = Path(__file__).resolve().parent.parent / "research" / "results" / "generalisation" / "seed0"


def timed(fn) -> tuple[float, object]:
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def plant_floor(fmu: Path, episodes: int, steps: int, h: float) -> float:
    """The same number of plant steps, one instance, no policy, no geometry."""
    with Plant(fmu, step_size=h, parameters={"disturbance_gain": 1.0}) as plant:
        t0 = time.perf_counter()
        for e in range(episodes):
            plant.reset()
            for k in range(steps):
                plant.step(15.0, 5.0 if (k + e) % 3 else -5.0)
        return time.perf_counter() - t0


def plant_floor_two_processes(fmu: Path, episodes: int, steps: int, h: float) -> float:
    """The same plant steps split over two processes started before the clock runs."""
    context = multiprocessing.get_context("fork")
    with context.Pool(2) as pool:
        pool.map(abs, [0, 0])  # workers up
        t0 = time.perf_counter()
        pool.starmap(plant_floor, [(fmu, episodes // 2, steps, h)] * 2)
        return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--cosim-episodes", type=int, default=100)
    parser.add_argument("--batch", type=int, default=256, help="lanes of the batched path")
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args()
    fmu = ensure_fmu()
    scenarios = random_set(args.episodes, seed=7)
    conditions = Conditions(disturbance_gain=1.0)
    with tempfile.TemporaryDirectory(prefix="cdrloa-bench-validate-") as tmp:
        exported = export(RUN, Path(tmp) / "export", fmu_versions=(2,))
        loaded = onnx_policy(exported.onnx_path)
        h = loaded.metadata.control_interval
        floor = plant_floor(fmu, args.episodes, 50, h)
        floor_two = plant_floor_two_processes(fmu, args.episodes, 50, h)

        batched_loop = PolicyLoop(loaded.act, loaded.metadata, fmu, batch_size=args.batch)
        warm = scenarios[: batched_loop.batch_size]
        setup_batched, _ = timed(lambda: batched_loop.run(warm, conditions))  # instantiates
        batched, traces = timed(lambda: batched_loop.run(scenarios, conditions))
        batched_loop.close()

        single_loop = PolicyLoop(loaded.act, loaded.metadata, fmu, batch_size=1)
        single, single_traces = timed(lambda: single_loop.run(scenarios, conditions))
        single_loop.close()
        same = all(
            np.array_equal(a.states, b.states) for a, b in zip(traces, single_traces, strict=True)
        )

        backend = make_backend("local", 2)
        args_backend = dict(
            policy=exported.onnx_path, fmu=fmu, disturbance="on", figures=False, backend=backend
        )
        validate(scenarios="random:512:1", **args_backend)  # workers open plants and sessions
        two_workers, outcome = timed(
            lambda: validate(scenarios=f"random:{args.episodes}:7", **args_backend)
        )
        backend.close()
        same_backend = [e.success for e in outcome.results[0].episodes] == [
            bool(t.reached[1:].any() and not t.collided[1:].any()) for t in traces
        ]

        sensors = build_sensors_fmu(Path(tmp) / "Sensors.fmu", loaded.metadata.observation_config())
        with ClosedLoopSystem(fmu, sensors, exported.fmus[2], loaded.metadata) as system:
            subset = scenarios[: args.cosim_episodes]
            cosim, cosim_traces = timed(
                lambda: [system.run_episode(s, disturbance_gain=1.0) for s in subset]
            )
        cosim_same = all(
            np.array_equal(a.actions, b.actions) for a, b in zip(cosim_traces, traces, strict=False)
        )
    cosim_scaled = cosim * args.episodes / args.cosim_episodes
    success = np.mean([t.reached[1:].any() and not t.collided[1:].any() for t in traces])
    body = "\n".join(
        [
            "## Closed-loop validation (`python benchmarks/bench_validate.py`)",
            "",
            f"{args.episodes} episodes × 50 steps of 0.5 s on held-out random scenarios "
            f"(`random:{args.episodes}:7`), relative-mode committed policy "
            "(`research/results/generalisation/seed0`, exported), disturbance gain 1, figures "
            "off; one run, side by side.",
            "",
            "| path | seconds | per episode ms |",
            "|---|---|---|",
            f"| batched: {batched_loop.batch_size} lanes in lockstep, one batched ORT call per "
            f"step | {batched:.2f} | {1e3 * batched / args.episodes:.2f} |",
            f"| one episode at a time, ORT | {single:.2f} | {1e3 * single / args.episodes:.2f} |",
            f"| co-simulation, Vessel + Sensors + Controller FMUs, Gauss–Seidel "
            f"({args.cosim_episodes} episodes, scaled) | {cosim_scaled:.2f} | "
            f"{1e3 * cosim / args.cosim_episodes:.2f} |",
            f"| batched on the local backend, 2 workers (kept warm) | {two_workers:.2f} | "
            f"{1e3 * two_workers / args.episodes:.2f} |",
            f"| plant alone: the same FMU steps, one instance, no policy | {floor:.2f} | "
            f"{1e3 * floor / args.episodes:.2f} |",
            f"| plant alone, split over 2 processes | {floor_two:.2f} | "
            f"{1e3 * floor_two / args.episodes:.2f} |",
            "",
            f"Batched vs one at a time: **{single / batched:.1f}×** (target ≥ 3×); batched "
            f"{batched:.2f} s in one process, **{two_workers:.2f} s on 2 workers** (target ≤ 1 s; "
            f"not included: a first batch that instantiates the {batched_loop.batch_size} plants, "
            f"{setup_batched:.2f} s; the workers' first call). Same outcomes on 2 workers: "
            f"{same_backend}. Identical trajectories "
            f"batched and one at a time: {same}; co-simulation actions identical to the policy "
            f"path: {cosim_same}. "
            f"Success on this set: {success:.3f}.",
        ]
    )
    print(body)
    if not args.no_write:
        update_section("bench_validate", body)


if __name__ == "__main__":
    main()
