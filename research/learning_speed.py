"""Learning speed on the paper scenario over seeds (targets, paper's numbers in brackets):

- calm water: reliable success within <= 150 episodes, median over 5 seeds (paper: 300);
- with the eq. (11) disturbance: <= 1000 episodes (paper: 2500 + 2500).

Reliable success = the first of 4 consecutive successful greedy evaluations (every 10
episodes). Also compares the final greedy policies with the rule-based controller.
Run: `python research/learning_speed.py` (runs are kept in research/results/reproduction/runs/ and
reused or resumed).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from cdrloa.experiments.reproduce import Experiment, run_all, summarise

sys.path.insert(0, str(Path(__file__).parent))
from report import update_section  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--calm-episodes", type=int, default=300)
    parser.add_argument("--disturbed-episodes", type=int, default=1000)
    parser.add_argument("--workers", type=int, default=2)
    # shares its runs with `cdrloa reproduce --out research/results/reproduction --seeds 5`
    parser.add_argument("--out", type=Path, default=ROOT / "research" / "results" / "reproduction")
    parser.add_argument("--no-write", action="store_true", help="do not update research/RESULTS.md")
    args = parser.parse_args()

    seeds = list(range(args.seeds))
    targets = {False: 150, True: 1000}
    exps = [
        Experiment("basic", False, args.calm_episodes),
        Experiment("basic", True, args.disturbed_episodes),
    ]
    run_all(args.out, exps, seeds, args.workers)
    lines = [
        "## Learning speed (`python research/learning_speed.py`)",
        "",
        "Paper scenario, basic reward, guided exploration (the presets' rule-based guide), seeds",
        f"{seeds}; episodes to reliable success (first of 4 consecutive successful greedy",
        "evaluations, evaluated every 10 episodes; a run that never gets there counts as",
        "budget + 1). Kept greedy policies vs the rule-based controller on the same scenario.",
        "",
        "| setting | per seed | median | IQM | target | met | kept policy: success, from 20 "
        "perturbed starts | path [m] | return | rule-based: success, path [m], return |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for exp in exps:
        s = summarise(args.out, exp, seeds)
        target = targets[exp.disturbance]
        per_seed = " ".join("–" if r is None else str(r) for r in s["reliable_per_seed"])
        met = "yes" if s["reliable_success_median"] <= target else "**no**"
        lines.append(
            f"| {'disturbance' if exp.disturbance else 'calm'} | {per_seed} "
            f"| {s['reliable_success_median']:.0f} | {s['reliable_success_iqm']:.0f} "
            f"| ≤ {target} | {met} | {s['policy_success']:.2f}, "
            f"{np.mean(s['perturbed_per_seed']):.2f} | {s['path_length']:.1f} "
            f"| {s['return']:.0f} | {s['baseline_success']}, {s['baseline_path_length']:.1f}, "
            f"{s['baseline_return']:.0f} |"
        )
    report = "\n".join(lines)
    print(report)
    if not args.no_write:
        update_section("learning_speed", report)


if __name__ == "__main__":
    main()
