"""Processor-in-the-loop validation against onnxruntime in the loop, side by side: the shipped
policy (policies/avoid) exported, then the same held-out episodes flown by
`cdrloa validate --policy` (onnxruntime) and by `cdrloa validate --pil qemu-m4` (the exported C
on the emulated Cortex-M4F, closed with the vessel FMU on the host).

Reported: episodes per second of each and their ratio (one process each, back to back, the
PIL image's build included in its time), whether every episode took the same actions, and the
target's instructions per control step over the whole PIL validation (min / median / max,
QEMU `-icount shift=0`: instructions, not cycles) with a time at 168 MHz that is an estimate
only (one instruction per cycle, a lower bound).

Writes the "Processor-in-the-loop validation" section of BENCHMARKS.md. Needs
`make embedded-toolchain`. Run: `python benchmarks/bench_validate_pil.py [--scenarios SPEC]`.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from report import update_section  # noqa: E402

from cdrloa.export import export  # noqa: E402
from cdrloa.validate.command import validate  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def timed(**kwargs):
    started = time.perf_counter()
    outcome = validate(**kwargs)
    return outcome, time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, default=ROOT / "policies" / "avoid")
    parser.add_argument("--scenarios", default="certified:200:515")
    parser.add_argument("--out", type=Path, default=ROOT / "build" / "bench-validate-pil")
    parser.add_argument("--no-write", action="store_true", help="do not update BENCHMARKS.md")
    args = parser.parse_args()
    exported = export(args.run, args.out / "export", fmu_versions=())
    ours, ort_s = timed(policy=exported.onnx_path, scenarios=args.scenarios)
    pil, pil_s = timed(pil="qemu-m4", policy_dir=exported.out_dir, scenarios=args.scenarios)
    a, b = ours.results[0], pil.results[0]
    same = sum(
        np.array_equal(x.actions, y.actions) for x, y in zip(a.traces, b.traces, strict=True)
    )
    n = len(a.traces)
    stats = pil.info.instructions
    est = stats["estimate_ms"]
    body = "\n".join(
        [
            "## Processor-in-the-loop validation (`python benchmarks/bench_validate_pil.py`)",
            "",
            f"`policies/avoid` exported; `{args.scenarios}`, calm, Gauss–Seidel; one process each, "
            "back to back.",
            "",
            "| controller in the loop | episodes | seconds | episodes / s |",
            "|---|---|---|---|",
            f"| onnxruntime (`--policy`) | {n} | {ort_s:.1f} | {n / ort_s:.1f} |",
            f"| the C on the emulated Cortex-M4F (`--pil qemu-m4`, image build included) | {n} "
            f"| {pil_s:.1f} | {n / pil_s:.1f} |",
            "",
            f"Same actions at every step in **{same} of {n}** episodes. PIL costs "
            f"{pil_s / ort_s:.1f}× the onnxruntime loop's time.",
            "",
            f"Instructions per control step on the target over {stats['steps']} steps "
            f"(QEMU `-icount shift=0`, resolution {stats['resolution']}): min {stats['min']:,}, "
            f"median {stats['median']:,.0f}, max {stats['max']:,}. **Estimate** at 168 MHz, one "
            f"instruction per cycle (a lower bound; QEMU is not cycle-accurate): "
            f"{est['median']:.2f} ms median, {est['max']:.2f} ms max per 0.5 s control step.",
        ]
    )
    print(body)
    if not args.no_write:
        update_section("bench_validate_pil", body)


if __name__ == "__main__":
    main()
