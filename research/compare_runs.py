"""A lever's training run against a reference run of the same seed, by their evaluations on the
validation layouts: mean success and collision rates over the evaluations both runs made in a
window of episodes, and each run's best success up to the last shared episode.

Used for the lever comparisons in ``research/results/generalisation/levers.md`` (a lever run
against the preset's run): ``python research/compare_runs.py LEVER_RUN REFERENCE_RUN [--from
EPISODE]``, each a run directory with its ``evaluations.csv``.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from cdrloa.training.rundir import EVALUATIONS, open_log


def read_evaluations(run: Path) -> dict[int, tuple[float, float]]:
    """``{episode: (success_rate, collided_rate)}`` from ``run/evaluations.csv``."""
    path = run / EVALUATIONS
    try:
        f = open_log(path)  # the plain file or its .gz
    except FileNotFoundError:
        raise SystemExit(
            f"{path}: no evaluations.csv (is {run} a training run directory?)"
        ) from None
    with f:
        return {
            int(row["episode"]): (float(row["success_rate"]), float(row["collided_rate"]))
            for row in csv.DictReader(f)
        }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("lever", type=Path, help="the lever's run directory")
    parser.add_argument("reference", type=Path, help="the reference run directory")
    parser.add_argument("--from", dest="start", type=int, default=0, help="first episode")
    args = parser.parse_args()
    runs = {"lever": read_evaluations(args.lever), "reference": read_evaluations(args.reference)}
    episodes = sorted(e for e in runs["lever"] if e >= args.start and e in runs["reference"])
    if not episodes:
        raise SystemExit(f"the runs share no evaluation at or after episode {args.start}")
    last = episodes[-1]
    print(f"episodes {episodes[0]}-{last} ({len(episodes)} shared evaluations)")
    for name, evaluations in runs.items():
        success = sum(evaluations[e][0] for e in episodes) / len(episodes)
        collided = sum(evaluations[e][1] for e in episodes) / len(episodes)
        best = max((evaluations[e][0], e) for e in evaluations if e <= last)
        print(
            f"{name:9s} mean success {success:.2f}, collisions {collided:.2f}; "
            f"best {best[0]:.2f} at episode {best[1]}"
        )


if __name__ == "__main__":
    main()
