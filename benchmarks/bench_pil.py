"""Processor-in-the-loop on the emulated Cortex-M4F: throughput of the host <-> QEMU channel and
the target's instructions per control step, for the committed paper-mode run
(research/results/reproduction/runs/basic/seed0) and relative-mode run
(research/results/generalisation/seed0).

For each: export it, build the PIL firmware (`make -C export pil`), record closed-loop episodes
(the Python pipeline + onnxruntime, random layouts) and replay their sensors through
cdrloa.export.pil.PilTarget with 1, 8 and 64 lanes per round trip. Reported: steps per second
and episodes (of 50 steps) per second of the replay alone (the plant is not stepped: this is the
target side's cost, an upper bound for a PIL validation's rate), QEMU's start-up time, the
instruction count of `cdrloa_policy_step` (min / median / max over every replayed step, under
`-icount shift=0`, resolution 40 instructions) and, as an estimate only, that count as time at
168 MHz and one instruction per cycle. Every replay's actions are checked against the recording.

Writes the "Processor-in-the-loop" section of BENCHMARKS.md. Needs the cross toolchain and
QEMU (`make embedded-toolchain`). Run: `python benchmarks/bench_pil.py [--episodes N]
[--no-write]`.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import cdrloa
from cdrloa.export import export
from cdrloa.export.pil import PilTarget, build_image, replay_episodes
from cdrloa.export.recording import record_episodes
from cdrloa.policy.onnx_policy import OnnxPolicy
from cdrloa.training.config import load_config

sys.path.insert(0, str(Path(__file__).parent))
from report import update_section  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
RUNS = {  # mode -> (run directory, first seed of the random layouts)
    "paper": (REPO / "research/results/reproduction/runs/basic/seed0", 0),
    "relative": (REPO / "research/results/generalisation/seed0", 10000),
}
LANE_COUNTS = (1, 8, 64)
CLOCK_HZ = 168e6  # a typical Cortex-M4F top clock (STM32F4); an estimate's assumption only


def measure(mode: str, work: Path, episodes: int) -> dict:
    run_dir, first_seed = RUNS[mode]
    out = export(run_dir, work / "export", fmu_versions=()).out_dir
    settings = {**load_config(run_dir / "config.toml").env, "scenario": "random"}
    env = gym.make(cdrloa.ENV_ID, **settings)
    try:
        rec = record_episodes(
            env, OnnxPolicy(out / "policy.onnx"), range(first_seed, first_seed + episodes)
        )
    finally:
        env.close()
    image = build_image(out / "c", work / "build")
    t0 = time.perf_counter()
    target = PilTarget(image)
    start_s = time.perf_counter() - t0
    rates, instructions = {}, None
    with target:
        for lanes in LANE_COUNTS:
            t0 = time.perf_counter()
            replays = replay_episodes(target, rec.sensors, lanes=lanes)
            seconds = time.perf_counter() - t0
            for got, expected in zip(replays, rec.actions, strict=True):
                if not np.array_equal(got.actions, expected):
                    raise SystemExit(f"{mode}: the target's actions differ from the recording")
            rates[lanes] = (rec.steps / seconds, len(rec.actions) / seconds)
            instructions = np.concatenate([r.instructions for r in replays])
        calibration = target.calibrate(1_000_000)
    return {
        "mode": mode,
        "network": target.info.network,
        "episodes": len(rec.actions),
        "steps": rec.steps,
        "start_s": start_s,
        "rates": rates,
        "instructions": instructions,
        "calibration": calibration,
    }


def report(results: list[dict], qemu: str) -> str:
    lines = [
        "## Processor-in-the-loop (`python benchmarks/bench_pil.py`)",
        "",
        f"The exported C policy on the emulated Cortex-M4F ({qemu}, `-M mps2-an386 -icount "
        "shift=0`), firmware `export/pil/pil.c` built by `make -C export pil` (`-O2`, hard-float "
        "FPv4-SP, newlib-nano), driven from the host by `cdrloa.export.pil.PilTarget` over "
        "QEMU's stdin/stdout (semihosting), replaying the sensors of closed-loop episodes "
        "recorded with the Python pipeline + onnxruntime on random layouts (every action "
        "checked equal). The plant is not stepped here: the rates are the target side's, an "
        "upper bound for a PIL validation.",
        "",
        "| policy | episodes × steps | QEMU start | "
        + " | ".join(f"{n} lane{'s' if n > 1 else ''}: steps/s (episodes/s)" for n in LANE_COUNTS)
        + " |",
        "|---|---|---|" + "---|" * len(LANE_COUNTS),
    ]
    for r in results:
        cells = [f"{r['rates'][n][0]:,.0f} ({r['rates'][n][1]:.1f})" for n in LANE_COUNTS]
        lines.append(
            f"| {r['mode']} | {r['episodes']} × 50 | {r['start_s']:.2f} s | "
            + " | ".join(cells)
            + " |"
        )
    lines += [
        "",
        "Instructions per `cdrloa_policy_step` on the target: QEMU's deterministic instruction "
        "count (`-icount shift=0`: 1 ns of virtual time per guest instruction) read from "
        "SysTick (25 MHz: 40 instructions per tick) around the call, so the resolution is 40 "
        "instructions. These are **instructions, not cycles**: QEMU is not cycle-accurate. The "
        "time column is an **estimate** at 168 MHz and one instruction per cycle (a real M4F "
        "needs more cycles per instruction: flash wait states, loads, the soft-float `double` "
        "routines), so read it as a lower bound.",
        "",
        "| policy | network | min | median | max | estimate at 168 MHz (median, 1 instruction "
        "per cycle) | scale check: a loop of 2,000,000 instructions measures |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in results:
        ins = r["instructions"]
        lines.append(
            f"| {r['mode']} | `{r['network']}` | {ins.min():,} | {np.median(ins):,.0f} | "
            f"{ins.max():,} | {np.median(ins) / CLOCK_HZ * 1e3:.2f} ms | {r['calibration']:,} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=100, help="per policy (default 100)")
    parser.add_argument("--no-write", action="store_true", help="print only; leave BENCHMARKS.md")
    args = parser.parse_args()
    if shutil.which("qemu-system-arm") is None or shutil.which("arm-none-eabi-gcc") is None:
        raise SystemExit("qemu-system-arm / arm-none-eabi-gcc not found: `make embedded-toolchain`")
    qemu = subprocess.run(["qemu-system-arm", "--version"], capture_output=True, text=True)
    qemu_version = qemu.stdout.splitlines()[0].replace(" emulator", "")
    with tempfile.TemporaryDirectory(prefix="cdrloa-pil-") as tmp:
        results = []
        for mode in RUNS:
            work = Path(tmp) / mode
            work.mkdir()
            results.append(measure(mode, work, args.episodes))
    body = report(results, qemu_version)
    print(body)
    if not args.no_write:
        update_section("bench_pil", body)


if __name__ == "__main__":
    main()
