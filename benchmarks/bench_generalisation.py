"""Learned policy vs the rule-based controller on random scenarios (relative observation mode).

Trains the ``random-relative`` preset (a new random obstacle field every episode) and evaluates
the final greedy policy and the rule-based controller on the same held-out scenarios, never
seen in training or in the run's evaluations. Also compares both on the paper scenario.
Run: `python benchmarks/bench_generalisation.py` (the run is kept in results/generalisation/).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

import cdrloa
from cdrloa.agent import DQN
from cdrloa.config import preset
from cdrloa.controllers import RuleBasedController
from cdrloa.evaluation import evaluate
from cdrloa.train import check_same_run, train_or_reuse

sys.path.insert(0, str(Path(__file__).parent))
from report import update_section  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
HELD_OUT = range(50_000, 50_200)  # training uses seeds from 0, evaluations 10 000-10 019


def row(name: str, results) -> str:
    def mean(attr):
        return float(np.mean([getattr(r, attr) for r in results]))

    success = float(np.mean([r.success for r in results]))
    return (
        f"| {name} | {success:.2f} | {mean('reached'):.2f} | {mean('collided'):.2f} "
        f"| {mean('episode_return'):.0f} | {mean('final_distance'):.2f} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=1500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "generalisation")
    parser.add_argument("--no-write", action="store_true", help="do not update BENCHMARKS.md")
    args = parser.parse_args()

    config = preset("random-relative").replace(episodes=args.episodes, seed=args.seed)
    run = args.out / f"seed{args.seed}"
    check_same_run(run, config, "bench_generalisation", hint="Use another --out or delete it")
    train_or_reuse(config, run, progress=True)
    agent = DQN.load(run / "policy.pt")

    lines = [
        "## Learned policy vs rule-based controller (`python benchmarks/bench_generalisation.py`)",
        "",
        f"`random-relative` preset ({args.episodes} training episodes, seed {args.seed}; relative",
        "observation, a new random scenario per episode, obstacle weight −200). Greedy policy",
        f"and rule-based controller on the same {len(HELD_OUT)} held-out random scenarios.",
        "",
        "| controller | success | reached | collided | return | final distance [m] |",
        "|---|---|---|---|---|---|",
    ]
    env = gym.make(cdrloa.ENV_ID, **config.env)
    lines.append(row("DQN (learned)", evaluate(env, agent.predict, HELD_OUT)))
    lines.append(row("rule-based", evaluate(env, RuleBasedController(env).predict, HELD_OUT)))
    env.close()
    report = "\n".join(lines)
    print(report)
    if not args.no_write:
        update_section("bench_generalisation", report)


if __name__ == "__main__":
    main()
