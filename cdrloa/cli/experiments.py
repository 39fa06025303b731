"""``cdrloa reproduce`` (the paper's section-5 experiments) and ``cdrloa sweep`` (grid or random
search over configuration keys × seeds)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_parsers(sub) -> None:
    p = sub.add_parser("reproduce", help="re-run the paper's section 5 experiments")
    p.add_argument(
        "--out",
        type=Path,
        default=Path("runs") / "reproduction",
        help="output directory (default runs/reproduction)",
    )
    p.add_argument(
        "--seeds",
        type=int,
        default=3,
        metavar="N",
        help="how many seeds (0..N-1) per experiment: a count, not a seed (default 3)",
    )
    p.add_argument(
        "--calm-episodes",
        type=int,
        default=300,
        help="training episodes of each calm-water experiment (default 300)",
    )
    p.add_argument(
        "--disturbed-episodes",
        type=int,
        default=1000,
        help="training episodes of each experiment with the disturbance (default 1000)",
    )
    p.add_argument(
        "--workers", type=int, help="training runs at once (default 2; ray: the cluster's CPUs)"
    )
    p.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="local process pool, or Ray tasks (RAY_ADDRESS: a cluster)",
    )
    p.add_argument(
        "--unguided",
        action="store_true",
        help="explore without the rule-based guide (paper-unguided preset)",
    )
    p.add_argument(
        "--learners",
        type=int,
        help="learners per seed at most: a fresh one while none has kept a verified "
        "policy (default 3; 1: no restarts)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_reproduce)

    p = sub.add_parser("sweep", help="grid or random search over config keys x seeds")
    p.add_argument("sweep_file", type=Path, help="a sweep TOML file (see cdrloa.experiments.sweep)")
    p.add_argument("--out", type=Path, help="output directory (default runs/sweeps/NAME)")
    p.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="local process pool, or a Ray Tune grid (RAY_ADDRESS: a cluster)",
    )
    p.add_argument(
        "--workers", type=int, help="trials at once (default: one per core; ray: cluster CPUs)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_sweep)


def _reproduce(args: argparse.Namespace) -> int:
    from ..experiments.reproduce import LEARNERS, reproduce
    from ..training.config import ConfigError

    flags = (
        ("--seeds", args.seeds),
        ("--workers", args.workers),
        ("--learners", args.learners),
        ("--calm-episodes", args.calm_episodes),
        ("--disturbed-episodes", args.disturbed_episodes),
    )
    for flag, value in flags:
        if value is not None and value < 1:
            raise ConfigError(f"{flag} = {value} must be at least 1")
    seeds = list(range(args.seeds))
    workers = args.workers or (2 if args.backend == "local" else None)
    reproduce(
        args.out,
        seeds,
        args.calm_episodes,
        args.disturbed_episodes,
        workers,
        args.backend,
        unguided=args.unguided,
        learners=args.learners or LEARNERS,
        progress=not args.quiet,
    )
    print(f"results: {args.out / 'results.md'}, figures in {args.out / 'figures'}")
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from ..experiments.sweep import load_sweep, run_sweep

    sweep = load_sweep(args.sweep_file)
    out = args.out or Path("runs") / "sweeps" / sweep.name
    outcome = run_sweep(
        sweep, out, backend=args.backend, workers=args.workers, progress=not args.quiet
    )
    for row in outcome.ranking[:5]:
        validation = (
            f", validation success {row['validation_success']:.3f}"
            if sweep.validation is not None
            else ""
        )
        print(
            f"#{row['rank']} {row['configuration']} ({row['finished']}/{row['seeds']} seeds): "
            f"{reliable_text(row)}, final success rate "
            f"{row['final_success_rate']:.2f}{validation}"
        )
    print(f"summary: {out / 'summary.md'} ({len(outcome.results)} trials)")
    for trial, result in outcome.failed:
        print(f"cdrloa sweep: trial {trial.id} failed: {result['error']}", file=sys.stderr)
    return 1 if outcome.failed else 0


def reliable_text(row: dict) -> str:
    """The median episode of reliable success of a ranking row, in words: runs that never got
    there count as budget + 1 in the median, which is said as "never within BUDGET"."""
    median, budget = row["reliable_success_median"], row["budget"]
    never = sum(1 for x in row["reliable_per_seed"] if x is None)
    if median != median:  # NaN: no finished seed
        return "reliable success: no finished seed"
    if median > budget:
        return (
            f"reliable success median: never within {budget} episodes "
            f"({never} of {row['finished']} seeds never)"
        )
    nevers = f"; {never} of {row['finished']} seeds never" if never else ""
    return f"reliable success median {median:g} episodes{nevers}"
