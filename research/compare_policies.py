"""Kept policies of training runs side by side on validation layouts (the stream training
evaluates on, seeds >= 10**9, never a held-out set), many more than a run's own evaluations:
for choosing between runs before the one measurement on held-out streams.

    python research/compare_policies.py policies/avoid RUN_DIR... --layouts 1000

Each run flies the same layouts, greedy, under each condition (scenario family, actuation
delay, disturbance gain); prints success and collisions with Wilson 95 % intervals."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cdrloa.export.errors import ExportError
from cdrloa.export.run import load_run
from cdrloa.training.distill import greedy
from cdrloa.training.lanes import EnvLanes
from cdrloa.util.stats import wilson_interval
from cdrloa.util.threads import configure_torch_threads

CONDITIONS = (  # (scenario, actuation delay s, disturbance gain)
    ("certified", 0.0, 0.0),
    ("certified", 0.5, 0.0),
    ("cluttered", 0.0, 0.0),
)


def rate(hits: int, n: int) -> str:
    lo, hi = wilson_interval(hits, n)
    return f"{100 * hits / n:5.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]"


def condition_env(env: dict, scenario: str, delay: float, gain: float) -> dict:
    """``env`` (a run's env settings) fixed to one condition, without sensor latency."""
    fixed = dict(scenario=scenario, actuation_delay=delay, disturbance=gain, sensor_latency=0.0)
    return {**env, **fixed}


def outcome_rates(outcomes: list[str]) -> str:
    """ "success S, collision C" of episode outcomes, each with its Wilson 95 % interval."""
    n = len(outcomes)
    return (
        f"success {rate(outcomes.count('success'), n)}, "
        f"collision {rate(outcomes.count('collision'), n)}"
    )


def refuse(message: str) -> int:
    print(f"compare_policies: {message}", file=sys.stderr)
    return 2


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run directories (policy.pt)")
    parser.add_argument("--layouts", type=int, default=1000)
    parser.add_argument("--first-seed", type=int, default=1_000_001_000)
    parser.add_argument("--lanes", type=int, default=50)
    parser.add_argument(
        "--symmetrise",
        action="store_true",
        help="fly each policy as the port-starboard symmetric network of its weights",
    )
    args = parser.parse_args()
    if args.first_seed < 10**9:
        return refuse("--first-seed must be >= 10**9 (the validation stream)")
    if args.layouts < 1 or args.lanes < 1:
        return refuse("--layouts and --lanes must be at least 1")
    try:
        runs = [load_run(run_dir) for run_dir in args.runs]
    except ExportError as exc:
        return refuse(str(exc))
    if args.symmetrise:
        for run_dir, run in zip(args.runs, runs, strict=True):
            if run.agent.mirror is None:
                return refuse(
                    f"{run_dir}: --symmetrise needs the observation's mirror map, which only "
                    f"relative observations have (this run's: {run.config.env['obs_mode']})"
                )
    configure_torch_threads()
    seeds = list(range(args.first_seed, args.first_seed + args.layouts))
    for run_dir, run in zip(args.runs, runs, strict=True):
        net = run.agent.q_net.eval()
        if args.symmetrise and not net.symmetric:
            net = net.with_mirror(run.agent.mirror)
        for scenario, delay, gain in CONDITIONS:
            lanes = EnvLanes(condition_env(run.config.env, scenario, delay, gain), args.lanes)
            try:
                episodes = lanes.run_all(seeds, lambda obs, _, net=net: greedy(net, obs))
            finally:
                lanes.close()
            print(
                f"{str(run_dir):28} {scenario:9} delay {delay:g} s gain {gain:g}: "
                f"{outcome_rates([e.outcome for e in episodes])}",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
