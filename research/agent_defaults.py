"""Why the training presets use the agent defaults they do: earlier vs current AGENT_DEFAULTS.

Trains the paper scenario (basic reward) calm and with disturbance for ``--episodes`` each, over
``--seeds`` seeds, once with the earlier defaults (hard target copy every C = 50 updates,
epsilon 1 -> 0.05 over 5000 steps) and once with the current ones (Polyak tau = 0.02, epsilon
1 -> 0.02 over 3000 steps); everything else is the same. Reports episodes to reliable success.
Run: `python research/agent_defaults.py` (~8 min on 2 cores; runs go to a temporary folder
unless `--out` is given).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from cdrloa.training.config import AGENT_DEFAULTS
from cdrloa.training.presets import preset
from cdrloa.training.train import train

sys.path.insert(0, str(Path(__file__).parent))
from report import update_section  # noqa: E402

EARLIER = {**AGENT_DEFAULTS, "target_update": "hard", "eps_decay": 5000, "eps_end": 0.05}
VARIANTS = {"earlier": EARLIER, "current": dict(AGENT_DEFAULTS)}


def one(job: tuple[str, bool, int, int, Path]) -> tuple[str, bool, int, int | None, float]:
    variant, disturbed, seed, episodes, out = job
    config = preset("paper-disturbed" if disturbed else "paper").replace(
        episodes=episodes, seed=seed, agent=VARIANTS[variant]
    )
    run = out / f"{variant}-{'disturbed' if disturbed else 'calm'}-seed{seed}"
    result = train(config, run, progress=False)
    return variant, disturbed, seed, result.reliable_success_episode, result.final_success_rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=300)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, help="keep the runs here (default: a temp folder)")
    parser.add_argument("--no-write", action="store_true", help="do not update research/RESULTS.md")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp)
        jobs = [
            (variant, disturbed, seed, args.episodes, out)
            for disturbed in (False, True)
            for variant in VARIANTS
            for seed in range(args.seeds)
        ]
        with ProcessPoolExecutor(max_workers=args.workers) as pool:
            results = list(pool.map(one, jobs))

    censored = args.episodes + 1  # a run that never becomes reliable
    lines = [
        "## Agent defaults, earlier vs current (`python research/agent_defaults.py`)",
        "",
        f"Paper scenario, basic reward, {args.episodes} episodes, seeds 0–{args.seeds - 1}; "
        "episodes to reliable success (– never: counted as budget + 1 in the median). Earlier: "
        "hard target copy every 50 updates, ε 1 → 0.05 over 5000 steps. Current "
        "(`AGENT_DEFAULTS`): Polyak τ = 0.02, ε 1 → 0.02 over 3000 steps.",
        "",
        "| setting | defaults | per seed | median | final success (mean) |",
        "|---|---|---|---|---|",
    ]
    for disturbed in (False, True):
        for variant in VARIANTS:
            rows = [r for r in results if r[0] == variant and r[1] == disturbed]
            reliable = [r[3] for r in rows]
            per_seed = " ".join("–" if e is None else str(e) for e in reliable)
            median = statistics.median(censored if e is None else e for e in reliable)
            final = statistics.mean(r[4] for r in rows)
            lines.append(
                f"| {'disturbance' if disturbed else 'calm'} | {variant} | {per_seed} "
                f"| {median:.0f} | {final:.2f} |"
            )
    report = "\n".join(lines)
    print(report)
    if not args.no_write:
        update_section("agent_defaults", report)


if __name__ == "__main__":
    main()
