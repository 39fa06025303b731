"""The privileged teacher told the actuation delay against the delay-agnostic one
(``PrivilegedMPC(assume_delays=...)``: it plans under each assumed delay and scores each action
by its mean), flown on validation layouts (seeds >= 10**9, never a held-out set) under delays
it is told nothing about. A student without the delay among its inputs can only learn what
the second one does.

    python research/delay_agnostic_teacher.py --layouts 200 --assume 0,0.25,0.5

Prints success and collisions with Wilson 95 % intervals per (scenario, delay, disturbance)."""

from __future__ import annotations

import argparse
import sys

import numpy as np
from compare_policies import condition_env, outcome_rates  # research/, beside this script

from cdrloa.control.privileged_mpc import PrivilegedMPC, check_assumed_delays
from cdrloa.training.lanes import EnvLanes
from cdrloa.training.presets import preset

CONDITIONS = (  # (scenario, actuation delay s, disturbance gain)
    ("certified", 0.0, 0.0),
    ("certified", 0.25, 0.0),
    ("certified", 0.5, 0.0),
    ("certified", 0.6, 0.0),
    ("certified", 0.5, 1.0),
    ("cluttered", 0.0, 0.0),
    ("cluttered", 0.5, 0.0),
)


def fly(env: dict, seeds: list[int], lanes: int, teacher_settings: dict) -> list[str]:
    """The outcomes of the teacher acting alone on ``seeds``."""
    pool = EnvLanes(env, lanes)
    teachers = [PrivilegedMPC.from_env(e, **teacher_settings) for e in pool.envs]
    try:
        episodes = pool.run_all(
            seeds,
            lambda obs, index: np.array(
                [teachers[i].predict(o) for o, i in zip(obs, index, strict=True)]
            ),
        )
        return [e.outcome for e in episodes]
    finally:
        pool.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layouts", type=int, default=200)
    parser.add_argument("--first-seed", type=int, default=1_000_003_000)
    parser.add_argument("--assume", default="0,0.25,0.5", help="assumed delays, s")
    parser.add_argument("--lanes", type=int, default=10)
    args = parser.parse_args()
    try:
        assumed = [float(d) for d in args.assume.split(",")]
        check_assumed_delays(assumed, 0.5)
    except ValueError as exc:
        print(f"delay_agnostic_teacher: --assume: {exc}", file=sys.stderr)
        return 2
    if args.first_seed < 10**9 or args.layouts < 1 or args.lanes < 1:
        print(
            "delay_agnostic_teacher: --first-seed must be >= 10**9 and --layouts, --lanes >= 1",
            file=sys.stderr,
        )
        return 2
    seeds = list(range(args.first_seed, args.first_seed + args.layouts))
    base = preset("avoid").env
    for scenario, delay, gain in CONDITIONS:
        env = condition_env(base, scenario, delay, gain)
        for name, settings in (
            ("told the delay", {}),
            (f"assumes {assumed}", {"assume_delays": assumed}),
        ):
            outcomes = fly(env, seeds, args.lanes, settings)
            print(
                f"{scenario:9} delay {delay:4g} s gain {gain:g}  {name:26} "
                f"{outcome_rates(outcomes)}",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
