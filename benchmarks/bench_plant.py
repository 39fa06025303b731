"""Plant step cost, measured side by side in one run (target: hot path <= 3x the pure-C loop).

1. fmpy's convenience API: FMU2Slave.setReal / doStep / getReal (new ctypes arrays per call);
2. cdrloa.plant.vessel.Plant.step: the same FMI calls over preallocated arrays;
3. a pure-C loop over the same model code (vessel.c via the model interface, no FMI, no Python).

Also reports reset() against re-instantiating the FMU. Run: `python benchmarks/bench_plant.py`.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

from cdrloa.fmi.builder import BASE_FLAGS, DEFAULT_SOURCE_DIR, build_fmu, find_compiler
from cdrloa.plant.vessel import INPUTS, OUTPUTS, Plant

sys.path.insert(0, str(Path(__file__).parent))
from report import update_section  # noqa: E402

THRUSTS = [(5.0 + (i % 3), 5.0 if i & 1 else -5.0) for i in range(3000)]


def best_of(repeats: int, fn) -> float:
    return min(fn() for _ in range(repeats))


def time_fmpy(fmu: Path, h: float, n: int) -> float:
    md = read_model_description(str(fmu))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    unzip = extract(str(fmu))
    slave = FMU2Slave(
        guid=md.guid, unzipDirectory=unzip, modelIdentifier=md.coSimulation.modelIdentifier
    )
    slave.instantiate()
    slave.setupExperiment(startTime=0.0)
    slave.enterInitializationMode()
    slave.exitInitializationMode()
    ins, outs = [vr[k] for k in INPUTS], [vr[k] for k in OUTPUTS]
    t = 0.0
    start = time.perf_counter()
    for i in range(n):
        slave.setReal(ins, list(THRUSTS[i % len(THRUSTS)]))
        slave.doStep(t, h)
        slave.getReal(outs)
        t += h
    elapsed = time.perf_counter() - start
    slave.terminate()
    slave.freeInstance()
    return elapsed / n * 1e6


def time_plant(plant: Plant, h: float, n: int) -> float:
    plant.step_size = h
    plant.reset()
    step = plant.step
    start = time.perf_counter()
    for i in range(n):
        step(*THRUSTS[i % len(THRUSTS)])
    return (time.perf_counter() - start) / n * 1e6


def build_c_loop(out_dir: Path) -> Path:
    exe = out_dir / "bench_model"
    src = DEFAULT_SOURCE_DIR
    cmd = [
        find_compiler(),
        *BASE_FLAGS,
        f"-I{src / 'glue'}",
        f"-I{src / 'vessel'}",
        str(Path(__file__).parent / "c" / "bench_model.c"),
        str(src / "vessel" / "vessel.c"),
        str(src / "vessel" / "vessel_binding.c"),
        "-o",
        str(exe),
        "-lm",
    ]
    subprocess.run(cmd, check=True)
    return exe


def time_c(exe: Path, h: float, n: int) -> float:
    out = subprocess.run([str(exe), str(h), str(n)], check=True, capture_output=True, text=True)
    return float(out.stdout.split()[0])


def time_resets(plant: Plant, n: int) -> float:
    start = time.perf_counter()
    for _ in range(n):
        plant.reset()
    return (time.perf_counter() - start) / n * 1e6


def time_instantiation(fmu: Path, n: int) -> float:
    start = time.perf_counter()
    for _ in range(n):
        Plant(fmu).close()
    return (time.perf_counter() - start) / n * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--no-write", action="store_true", help="do not update BENCHMARKS.md")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        fmu = build_fmu(tmp / "Vessel.fmu")
        exe = build_c_loop(tmp)
        rows = []
        with Plant(fmu) as plant:
            for h in (0.1, 0.5):
                n = args.steps
                c = best_of(args.repeats, lambda h=h, n=n: time_c(exe, h, n))
                hot = best_of(args.repeats, lambda h=h, n=n: time_plant(plant, h, n))
                conv = best_of(args.repeats, lambda h=h, n=n: time_fmpy(fmu, h, n // 4))
                rows.append((h, conv, hot, c))
            reset_us = best_of(args.repeats, lambda: time_resets(plant, 10_000))
        inst_us = best_of(3, lambda: time_instantiation(fmu, 50))

    lines = [
        "## Plant step (`python benchmarks/bench_plant.py`)",
        "",
        "µs per communication step, vessel FMU (FMI 2.0, disturbance on, RK4 sub-step 0.01 s),",
        "best of repeated runs. Target: `cdrloa.plant.vessel` hot path ≤ 3× the pure-C loop.",
        "",
        "| step h | fmpy convenience API | cdrloa.plant.vessel hot path | pure-C loop | hot / C "
        "| fmpy / hot |",
        "|---|---|---|---|---|---|",
    ]
    for h, conv, hot, c in rows:
        lines.append(
            f"| {h} s | {conv:.2f} | {hot:.2f} | {c:.2f} | **{hot / c:.2f}×** | {conv / hot:.1f}× |"
        )
    lines += [
        "",
        f"`Plant.reset()`: {reset_us:.2f} µs; creating a `Plant` (extract + instantiate + "
        f"free): {inst_us:.0f} µs, i.e. {inst_us / reset_us:.0f}× a reset.",
    ]
    report = "\n".join(lines)
    print(report)
    if not args.no_write:
        update_section("bench_plant", report)


if __name__ == "__main__":
    main()
