"""The reproduction's report: per experiment the learning speed over seeds and the kept
policies' checks (``summarise``), the figures, ``results.md`` with the paper's claims checked
and ``results.csv`` (``report``)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
from matplotlib.figure import Figure

from ... import ENV_ID
from ...env.render import plot_controls, plot_episode
from ...training.config import ConfigError
from ...training.rundir import reliable_episode
from ...util.atomic import atomic_open, remove_stale_temp_files, write_text_atomic
from ...util.stats import iqm, median
from .checks import CHECK_PASS, baseline_episode, greedy_episode, perturbed_success
from .plan import (
    LEARNER_SEED_STRIDE,
    LEARNERS,
    REWARDS,
    Experiment,
    evaluations,
    kept_run,
    learner_runs,
)


def summarise(out: Path, exp: Experiment, seeds: list[int], learners: int = LEARNERS) -> dict:
    if not seeds:
        raise ConfigError("seeds: at least one seed is needed")
    config = exp.config(seeds[0])  # the success rule the runs were trained and judged with
    threshold, window = config.success_threshold, config.reliable_window
    firsts, reliables, finals, greedy, perturbed = [], [], [], [], []
    trained, tried, verified = [], [], []
    for seed in seeds:
        evals = evaluations(out, exp, seed)  # the learning speed is the first learner's
        runs = learner_runs(out, exp, seed, learners)
        trained.append(sum(s["episodes_trained"] for _, s in runs))
        tried.append(len(runs))
        run, kept = kept_run(runs)
        rate = kept.get("selected_robust_success_rate")
        verified.append(None if rate is None else round(rate, 2))
        ok = [e for e in evals if e["success_rate"] >= threshold]
        firsts.append(int(ok[0]["episode"]) if ok else None)
        reliables.append(reliable_episode(evals, threshold, window))
        finals.append(evals[-1]["success_rate"] if evals else 0.0)
        greedy.append(greedy_episode(run / "policy.pt", exp))
        perturbed.append(perturbed_success(run / "policy.pt", exp))
    passing = [g.success and p >= CHECK_PASS for g, p in zip(greedy, perturbed, strict=True)]
    base = baseline_episode(exp)
    censored = [r if r is not None else exp.episodes + 1 for r in reliables]  # not reached
    return {
        "experiment": exp.name,
        "seeds": len(seeds),
        "budget": exp.episodes,
        "first_success_median": median(firsts),
        "reliable_success_median": float(np.median(censored)),
        "reliable_success_iqm": iqm(censored),
        "reliable_per_seed": reliables,
        "final_success_rate": float(np.mean(finals)),
        "trained_per_seed": trained,
        "learners_per_seed": tried,
        "verified_per_seed": verified,
        "policy_success": float(np.mean([g.success for g in greedy])),
        "perturbed_per_seed": [round(p, 2) for p in perturbed],
        "policies_passing": f"{sum(passing)}/{len(passing)}",
        "path_length": float(np.mean([g.path_length for g in greedy])),
        "final_distance": float(np.mean([g.final_distance for g in greedy])),
        "terminal_speed": float(np.mean([g.terminal_speed for g in greedy])),
        "drift_fraction": float(np.mean([g.drift_fraction for g in greedy])),
        "return": float(np.mean([g.episode_return for g in greedy])),
        "baseline_success": base.success,
        "baseline_path_length": base.path_length,
        "baseline_final_distance": base.final_distance,
        "baseline_terminal_speed": base.terminal_speed,
        "baseline_drift_fraction": base.drift_fraction,
        "baseline_return": base.episode_return,
        "_greedy": greedy,
        "_baseline": base,
    }


def episode_figures(figures: Path, exp: Experiment, greedy, baseline, seed: int) -> None:
    """Trajectories of the learned and the rule-based controller, and the learned controls."""
    env = gym.make(ENV_ID, **exp.env)
    env.reset(seed=0)
    inner = env.unwrapped
    scene = dict(
        obstacles=inner.scenario.obstacle_array(),
        goal=inner.scenario.goal,
        goal_tolerance=inner.scenario.goal_tolerance,
        sonar_range=inner.sonar_range,
    )
    plot_episode(
        figures / f"trajectory_{exp.name}.png",
        trajectory=greedy.trajectory,
        title=f"DQN, {exp.name} (seed {seed})",
        **scene,
    )
    plot_episode(
        figures / f"trajectory_{exp.name}_rule_based.png",
        trajectory=baseline.trajectory,
        title=f"rule-based controller, {exp.name}",
        **scene,
    )
    controls = greedy.controls
    plot_controls(
        figures / f"controls_{exp.name}.png",
        controls[:, 0],
        controls[:, 1],
        inner.control_interval,
        title=f"DQN control sequence, {exp.name}",
    )
    env.close()


def learning_curves(path: Path, out: Path, exps: list[Experiment], seeds: list[int]) -> None:
    """Greedy evaluation return over training, median and interquartile band over seeds."""
    band_figure(path, {exp.name: [evaluations(out, exp, s) for s in seeds] for exp in exps})


def band_figure(path: Path, runs: dict[str, list[list[dict]]]) -> None:
    """``runs``: label -> each seed's evaluation rows; greedy return and final distance over
    training, the median over seeds and the interquartile band, one line per label."""
    fig = Figure(figsize=(10, 4))
    axes = fig.subplots(1, 2)
    panels = (
        (axes[0], "mean_return", "greedy return"),
        (axes[1], "mean_final_distance", "final distance to goal [m]"),
    )
    for ax, metric, label in panels:
        for name, curves in runs.items():
            n = min(len(c) for c in curves)
            if n == 0:
                continue
            x = [c["episode"] for c in curves[0][:n]]
            y = np.array([[row[metric] for row in c[:n]] for c in curves])
            median = np.median(y, axis=0)
            q1, q3 = np.percentile(y, [25, 75], axis=0)
            (line,) = ax.plot(x, median, label=name)
            ax.fill_between(x, q1, q3, color=line.get_color(), alpha=0.2)
        ax.set_xlabel("training episode")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    if axes[0].lines:
        axes[0].legend(fontsize=8)
    fig.tight_layout()
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png", dpi=120)


TABLE_COLUMNS = (
    ("experiment", "experiment", "{}"),
    ("budget", "episode budget", "{:.0f}"),
    ("first_success_median", "episodes to first success (median)", "{:.0f}"),
    ("reliable_success_median", "episodes to reliable success (median)", "{:.0f}"),
    ("reliable_success_iqm", "reliable (IQM)", "{:.0f}"),
    ("reliable_per_seed", "reliable per seed", "{}"),
    ("final_success_rate", "last evaluation success", "{:.2f}"),
    ("trained_per_seed", "episodes trained per seed", "{}"),
    ("learners_per_seed", "learners per seed", "{}"),
    (
        "verified_per_seed",
        "kept policy: success from its 100 selection + verification starts, per seed",
        "{}",
    ),
    ("policy_success", "kept policy: success", "{:.2f}"),
    ("perturbed_per_seed", "kept policy: success from 20 perturbed starts, per seed", "{}"),
    ("policies_passing", "kept policies passing", "{}"),
    ("path_length", "path length [m]", "{:.1f}"),
    ("final_distance", "final distance [m]", "{:.2f}"),
    ("terminal_speed", "terminal speed [m/s]", "{:.2f}"),
    ("drift_fraction", "drift steps", "{:.2f}"),
    ("baseline_success", "rule-based success", "{}"),
    ("baseline_path_length", "rule-based path [m]", "{:.1f}"),
    ("baseline_terminal_speed", "rule-based terminal speed", "{:.2f}"),
)


def _fmt(fmt: str, value) -> str:
    if isinstance(value, float) and math.isnan(value):
        return "–"
    if isinstance(value, list):
        return " ".join("–" if v is None else str(v) for v in value)
    return fmt.format(value)


def claims(summaries: dict[str, dict]) -> list[str]:
    """The paper's qualitative claims, each with what our numbers say."""
    lines = []
    for suffix, label in (("", "calm water"), ("-disturbed", "with disturbance")):
        b, e, c = (summaries.get(r + suffix) for r in REWARDS)
        if not (b and e and c):
            continue
        verdict = "holds" if b["terminal_speed"] > e["terminal_speed"] else "does not hold"
        lines.append(
            f"- **Overshoot with the basic reward ({label})**: terminal speed basic "
            f"{b['terminal_speed']:.2f} m/s vs end-enhancement {e['terminal_speed']:.2f} m/s, "
            f"final distance {b['final_distance']:.2f} vs {e['final_distance']:.2f} m — "
            f"{verdict} (the end term should slow the vessel at the goal)."
        )
        verdict = "holds" if c["drift_fraction"] < e["drift_fraction"] else "does not hold"
        lines.append(
            f"- **Drift without the drift term ({label})**: share of steps with |u| < |v| "
            f"end-enhancement {e['drift_fraction']:.2f} vs comprehensive "
            f"{c['drift_fraction']:.2f} — {verdict}."
        )
        shortest = min(b["path_length"], e["path_length"])
        verdict = "holds" if c["path_length"] < shortest else "does not hold"
        lines.append(
            f"- **Shorter paths with the comprehensive reward ({label})**: path length "
            f"comprehensive {c['path_length']:.1f} m vs basic {b['path_length']:.1f} m and "
            f"end-enhancement {e['path_length']:.1f} m — {verdict}."
        )
    return lines


def report(
    out: Path, exps: list[Experiment], seeds: list[int], learners: int = LEARNERS
) -> dict[str, dict]:
    """results.md, results.csv and the figures of the finished runs; ``learners`` as given to
    ``run_all`` (the report states it)."""
    for exp in exps:  # every history checked before any figure or table is written
        for seed in seeds:
            evaluations(out, exp, seed)
    figures = out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    for folder in (out, figures):  # what killed writers of an earlier report left
        remove_stale_temp_files(folder)
    summaries = {}
    for exp in exps:
        s = summarise(out, exp, seeds, learners)
        summaries[exp.name] = s
        episode_figures(figures, exp, s["_greedy"][0], s["_baseline"], seeds[0])
    for disturbed in (False, True):
        group = [e for e in exps if e.disturbance == disturbed]
        if group:
            name = "learning_curves" + ("_disturbed" if disturbed else "")
            learning_curves(figures / f"{name}.png", out, group, seeds)

    keys = [k for k, _, _ in TABLE_COLUMNS]
    first = exps[0].config(seeds[0])  # the settings the report states
    noise = first.start_noise
    explore = (
        "unguided (`paper-unguided` preset: ez-greedy and a count bonus on the observed x, y)"
        if first.guide == "none"
        else "guided (80 % of the exploratory actions from the rule-based controller)"
    )
    header = "| " + " | ".join(h for _, h, _ in TABLE_COLUMNS) + " |"
    lines = [
        "# Reproduction of the paper's §5 experiments",
        "",
        f"Seeds: {seeds}. Exploration: {explore}. Greedy evaluation on the paper scenario"
        " every 10 episodes; *reliable*"
        " success = the first of 4 consecutive successful evaluations (reached the goal disc,"
        " no collision). Runs that never got there count as budget + 1 in the median/IQM."
        f" Training episodes start within ±{noise[0]:g} m, ±{noise[1]:g} rad of the paper's"
        " start (`start_noise`; evaluations start at it). Each run keeps its best-evaluated"
        " policy (nominal success, then success from 20 perturbed starts, then return;"
        " `policy.pt`, the last weights are `last_policy.pt`); a policy whose 20 starts score"
        " as well as the kept one's is verified on"
        f" {first.verification_starts} more (`verification_starts`) and judged on all"
        f" {len(first.selection_seeds) + first.verification_starts}, and a run whose kept"
        f" policy succeeds from fewer than {first.selection_target:.0%} of them at the budget's"
        " end trains on, up to the budget again, until it does (`selection_target`,"
        " `extra_episodes`). A seed whose run ends without such a policy starts a fresh learner"
        f" (seed s + k × {LEARNER_SEED_STRIDE:,}, `runs/<experiment>/seed<s>-restart<k>`), up to"
        f" {learners} in all, and delivers the first that has one (else the one with the best"
        " verified success). The learning-speed columns and curves are each seed's first"
        " learner's, over its budget."
        " The kept policy is checked on the paper scenario and on 20 other perturbed starts"
        " (±0.3 m, ±0.2 rad, a stream the selection never saw); it *passes* when it succeeds"
        f" on the first and on ≥ {CHECK_PASS:.0%} of the second. Path length, final distance,"
        " terminal speed and drift are from each seed's kept greedy policy (mean over seeds);"
        " the rule-based controller runs the same scenario.",
        "",
        header,
        "|" + "---|" * len(TABLE_COLUMNS),
    ]
    for s in summaries.values():
        lines.append("| " + " | ".join(_fmt(f, s[k]) for k, _, f in TABLE_COLUMNS) + " |")
    lines += ["", "## The paper's claims", "", *claims(summaries), "", "## Figures", ""]
    lines += [f"- `figures/{p.name}`" for p in sorted(figures.glob("*.png"))]
    write_text_atomic(out / "results.md", "\n".join(lines) + "\n")
    with atomic_open(out / "results.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        for s in summaries.values():
            writer.writerow({k: s[k] for k in keys})
    return summaries
