"""Learning the paper scenario without the hand-coded guide, against the guided preset.

Target (issue "layouts never seen"): reliable greedy success (the `paper` preset's definition:
4 consecutive successful evaluations, one every 10 episodes) within 300 episodes for at least
4 of 5 seeds, calm and with the disturbance.

Rows, 5 seeds each, calm and disturbed, 300 episodes, basic reward, training starts within
+-0.5 m, +-0.3 rad and policy selection as in the paper presets:

- guided: the `paper` preset (80 % of the exploratory actions from the rule-based controller);
- ez-greedy: no guide, an exploratory action held for a Zipf-distributed number of steps;
- ez-greedy + count bonus: and beta / sqrt(visits) for the 1 m cell of the observed x, y
  (beta = 10): the `paper-unguided` preset (`paper-disturbed-unguided` with the disturbance,
  whose budget is 1000 episodes; here 300).

Run: `python research/unguided.py` (about 8 minutes on 2 idle cores; runs are kept in
research/results/unguided/runs/ and reused). Seeds never used before:
`python research/unguided.py --first-seed 100 --seeds 10 --only "ez-greedy + count bonus"
--out research/results/unguided-fresh`. Writes research/results/unguided/unguided.md and a
research/RESULTS.md section.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from cdrloa.backend import make_backend
from cdrloa.experiments.reproduce import band_figure
from cdrloa.training.config import TrainConfig
from cdrloa.training.presets import preset
from cdrloa.training.rundir import check_same_run, read_evaluations, reliable_episode
from cdrloa.training.train import train_or_reuse

sys.path.insert(0, str(Path(__file__).parent))
from report import update_section  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "research" / "results" / "unguided"
VARIANTS = {  # exploration -> preset; "ez-greedy" is `paper-unguided` without its count bonus
    "guided": ("paper", {}),
    "ez-greedy": ("paper-unguided", {"novelty_bonus": 0.0, "novelty_features": []}),
    "ez-greedy + count bonus": ("paper-unguided", {}),
}


def config(variant: str, disturbed: bool, seed: int, episodes: int) -> TrainConfig:
    name, agent = VARIANTS[variant]
    base = preset(name)
    run = variant.replace(" + ", "-").replace(" ", "-") + ("-disturbed" if disturbed else "")
    return base.replace(
        name=run,
        episodes=episodes,
        seed=seed,
        env={**base.env, "disturbance": disturbed},
        agent={**base.agent, **agent},
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--first-seed", type=int, default=0, help="seeds first..first+seeds-1")
    parser.add_argument(
        "--only", action="append", choices=sorted(VARIANTS), help="these rows only (repeatable)"
    )
    parser.add_argument("--episodes", type=int, default=300)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=OUT)
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args()
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    jobs = [
        ((variant, disturbed), config(variant, disturbed, seed, args.episodes))
        for variant in args.only or VARIANTS
        for disturbed in (False, True)
        for seed in seeds
    ]
    dirs = [args.out / "runs" / c.name / f"seed{c.seed}" for _, c in jobs]
    for (_, cfg), run_dir in zip(jobs, dirs, strict=True):
        check_same_run(run_dir, cfg, "bench_unguided", hint="delete that run directory")
    with make_backend("local", args.workers) as backend:
        backend.map(train_or_reuse, [c for _, c in jobs], [d.resolve() for d in dirs])

    per_row: dict[tuple[str, bool], list] = {}
    curves: dict[bool, dict[str, list]] = {False: {}, True: {}}
    for ((variant, disturbed), cfg), run_dir in zip(jobs, dirs, strict=True):
        rows = read_evaluations(run_dir, cfg)
        curves[disturbed].setdefault(variant, []).append(rows)
        found = reliable_episode(rows, cfg.success_threshold, cfg.reliable_window)
        per_row.setdefault((variant, disturbed), []).append(found)
    lines = [
        "## Learning the paper scenario without the guide (`python research/unguided.py`)",
        "",
        f"Paper scenario, basic reward, {args.episodes} episodes, seeds {seeds}; everything "
        "else the `paper` preset's (training starts within ±0.5 m, ±0.3 rad, policy "
        "selection). Reliable = the first of 4 consecutive successful greedy evaluations (one "
        f"every 10 episodes); a seed that never gets there counts as {args.episodes + 1} in "
        "the median. Target: reliable within 300 episodes for ≥ 4 of 5 seeds, calm and "
        f"disturbed ({len(seeds)} seeds here). Learning curves (median and interquartile "
        "band over the seeds): "
        f"`{args.out.resolve().relative_to(ROOT).as_posix()}/curves.png`, `curves_disturbed.png`.",
        "",
        "| exploration | water | reliable per seed | reliable seeds | median |",
        "|---|---|---|---|---|",
    ]
    for (variant, disturbed), found in per_row.items():
        censored = [r if r is not None else args.episodes + 1 for r in found]
        shown = ", ".join("–" if r is None else str(r) for r in found)
        ok = sum(r is not None for r in found)
        water = "disturbed" if disturbed else "calm"
        lines.append(
            f"| {variant} | {water} | {shown} | {ok} / {len(found)} | {np.median(censored):.0f} |"
        )
    body = "\n".join(lines)
    print(body)
    if not args.no_write:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "unguided.md").write_text(body + "\n", encoding="utf-8")
        for disturbed, runs in curves.items():
            band_figure(args.out / f"curves{'_disturbed' if disturbed else ''}.png", runs)
        update_section("unguided" if args.out == OUT else f"unguided {args.out.name}", body)


if __name__ == "__main__":
    main()
