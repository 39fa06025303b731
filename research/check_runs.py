"""Checks that every committed run here is what its command trains: the `config.toml` of
results/generalisation/PRESET/seedS is `cdrloa train --preset PRESET --seed S`'s, and that of
results/reproduction[-unguided]/runs/EXPERIMENT/seedS[-restartK] is what `cdrloa reproduce`
trains there (so `cdrloa reproduce --out research/results/reproduction` reuses the runs instead
of training them again). Exits 1 naming each run that differs.

Run: `python research/check_runs.py`.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from cdrloa.experiments.reproduce import experiments
from cdrloa.training.presets import preset
from cdrloa.training.rundir import CONFIG, SUMMARY, check_same_run

RESULTS = Path(__file__).resolve().parent / "results"


def generalisation_runs():
    for name in ("generalise", "generalise-long-sonar"):
        for run in sorted((RESULTS / "generalisation" / name).glob("seed*")):
            seed = int(run.name.removeprefix("seed"))
            yield run, preset(name).replace(seed=seed)


def reproduction_runs():
    for folder, unguided in (("reproduction", False), ("reproduction-unguided", True)):
        for exp in experiments(unguided=unguided):
            for run in sorted((RESULTS / folder / "runs" / exp.name).glob("seed*")):
                seed, _, restart = run.name.removeprefix("seed").partition("-restart")
                yield run, exp.config(int(seed), int(restart or 0))


def main() -> int:
    failures, checked = [], 0
    for run, config in (*generalisation_runs(), *reproduction_runs()):
        if not (run / CONFIG).exists():
            continue
        checked += 1
        try:
            check_same_run(run, config, str(run.relative_to(RESULTS.parent)))
            name = json.loads((run / SUMMARY).read_text())["name"]
            if name != config.name:
                raise ValueError(f"{run}: summary.json names {name!r}, not {config.name!r}")
        except ValueError as exc:
            failures.append(str(exc))
    for failure in failures:
        print(failure, file=sys.stderr)
    print(f"{checked - len(failures)} of {checked} committed runs are their command's")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
