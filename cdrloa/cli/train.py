"""``cdrloa train``: one training run, from a preset or a TOML configuration."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parsers(sub) -> None:
    from ..training.presets import PRESETS

    p = sub.add_parser("train", help="train the DQN avoidance controller")
    source = p.add_mutually_exclusive_group()
    source.add_argument("--preset", choices=sorted(PRESETS), default="paper")
    source.add_argument("--config", type=Path, help="a TOML run configuration")
    p.add_argument("--episodes", type=int, help="override the number of episodes")
    p.add_argument("--seed", type=int, help="override the seed")
    p.add_argument("--out", type=Path, help="run directory (default runs/NAME-seedS)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_train)


def _train(args: argparse.Namespace) -> int:
    from ..training.config import load_config
    from ..training.presets import preset
    from ..training.train import train

    config = load_config(args.config) if args.config else preset(args.preset)
    changes = {k: v for k, v in (("episodes", args.episodes), ("seed", args.seed)) if v is not None}
    config = config.replace(**changes) if changes else config
    out = args.out or Path("runs") / f"{config.name}-seed{config.seed}"
    result = train(config, out, resume=args.resume, progress=not args.quiet)
    if config.method == "distill":
        meets = "meets" if result.selected_meets_targets else "does not meet"
        print(
            f"run {result.run_dir}: {result.episodes} episodes; the kept policy succeeds in "
            f"{result.selected_success_rate:.3f} of its evaluation episodes and {meets} the "
            "success threshold under every evaluation condition"
        )
        return 0
    print(
        f"run {result.run_dir}: first success at episode {result.first_success_episode}, "
        f"reliable success at episode {result.reliable_success_episode}, "
        f"final greedy success rate {result.final_success_rate:.2f}"
    )
    return 0
