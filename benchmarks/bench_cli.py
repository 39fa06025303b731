"""First contact: wall time of ``cdrloa --help`` as a user's shell runs it (a fresh process each
time, the venv's console script), median of 5 runs; target < 0.8 s. Also ``import cdrloa`` and,
for scale, ``import torch``, which the light commands no longer pay for.

Run: `python benchmarks/bench_cli.py` (writes the bench_cli section of BENCHMARKS.md).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from report import update_section  # noqa: E402

TARGET_S = 0.8
CLI = Path(sys.executable).parent / "cdrloa"  # the console script pip installed next to python


def wall_times(cmd: list[str], runs: int, cwd: str) -> list[float]:
    """Seconds per run of ``cmd`` in a fresh process; one untimed run first warms the OS cache."""
    subprocess.run(cmd, cwd=cwd, capture_output=True, check=True)
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        subprocess.run(cmd, cwd=cwd, capture_output=True, check=True)
        times.append(time.perf_counter() - start)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--no-write", action="store_true", help="print, leave BENCHMARKS.md")
    args = parser.parse_args()
    if not CLI.is_file():
        sys.exit(f"{CLI} not found: install cdrloa into this Python's environment first")
    commands = {
        "`cdrloa --help`": [str(CLI), "--help"],
        "`cdrloa build-fmu --help`": [str(CLI), "build-fmu", "--help"],
        "`python -c 'import cdrloa'`": [sys.executable, "-c", "import cdrloa"],
        "`python -c 'import torch'` (for scale)": [sys.executable, "-c", "import torch"],
    }
    rows = []
    with tempfile.TemporaryDirectory() as cwd:  # outside the checkout, as a user would be
        for label, cmd in commands.items():
            times = wall_times(cmd, args.runs, cwd)
            med, lo, hi = statistics.median(times), min(times), max(times)
            rows.append((label, med, lo, hi))
            print(f"{label}: median {med:.3f} s (min {lo:.3f}, max {hi:.3f})")
    help_median = rows[0][1]
    verdict = "meets" if help_median < TARGET_S else "MISSES"
    print(f"cdrloa --help: {help_median:.3f} s, {verdict} the target < {TARGET_S} s")
    if args.no_write:
        return
    table = "\n".join(
        f"| {row[0]} | **{row[1]:.2f}** | {row[2]:.2f} | {row[3]:.2f} |" for row in rows
    )
    update_section(
        "bench_cli",
        f"""## Command-line start-up (`python benchmarks/bench_cli.py`)

Wall time of a fresh process, as a shell runs it (the venv's `cdrloa` console script, from a
folder outside the checkout), {args.runs} runs after one untimed warm-up. Target: `cdrloa --help`
< {TARGET_S} s: the CLI, `cdrloa.training.config` and `import cdrloa` import neither torch nor (for
`import cdrloa`) gymnasium and numpy.

| command | median s | min s | max s |
|---|---|---|---|
{table}

`cdrloa --help`: {help_median:.2f} s, {verdict} the target.""",
    )


if __name__ == "__main__":
    main()
