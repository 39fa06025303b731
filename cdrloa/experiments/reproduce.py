"""The paper's §5 experiments, re-run: three reward functions, with and without disturbance,
over several seeds, with figures, a results table and the paper's qualitative claims checked.

Layout of ``OUT``: ``runs/<experiment>/seed<k>/`` (one training run each, resumable),
``figures/``, ``results.md``, ``results.csv``."""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
from matplotlib.figure import Figure

from .. import ENV_ID
from ..agent import DQN
from ..control.rule_based import RuleBasedController
from ..env.render import plot_controls, plot_episode
from ..training.config import ConfigError, TrainConfig
from ..training.evaluation import EpisodeResult, run_episode
from ..training.presets import preset
from ..training.rundir import check_same_run, read_evaluations, read_summary, reliable_episode
from ..training.train import train_or_reuse
from ..util.atomic import atomic_open, remove_stale_temp_files, write_text_atomic
from ..util.stats import iqm, median

REWARDS = ("basic", "end_enhancement", "comprehensive")


# Each run keeps a policy verified robust: one whose selection episodes (20 perturbed starts)
# score as well as the kept policy's flies 80 more, and the run trains on (up to its budget
# again) until the kept policy succeeds from VERIFIED_TARGET of its 100.
VERIFICATION_STARTS, VERIFIED_TARGET = 80, 0.95
# A seed whose run ends without such a policy (its learner settled on a policy that grazes an
# obstacle on its way to the goal: the paper's rewards barely punish it) starts a fresh learner,
# up to LEARNERS in all; learner k > 0 of seed s trains with seed s + k * LEARNER_SEED_STRIDE.
LEARNERS, LEARNER_SEED_STRIDE = 3, 1_000_000


@dataclass(frozen=True)
class Experiment:
    reward: str
    disturbance: bool
    episodes: int
    base: str = "paper"  # the preset of its settings: "paper" (guided) or "paper-unguided"

    @property
    def name(self) -> str:
        return self.reward + ("-disturbed" if self.disturbance else "")

    @property
    def env(self) -> dict:
        return {"reward": self.reward, "disturbance": self.disturbance}

    def config(self, seed: int, learner: int = 0) -> TrainConfig:
        return preset(self.base).replace(
            name=self.name, episodes=self.episodes, seed=seed + learner * LEARNER_SEED_STRIDE,
            env=self.env, verification_starts=VERIFICATION_STARTS,
            selection_target=VERIFIED_TARGET, extra_episodes=self.episodes,
        )  # fmt: skip

    def run_dir(self, out: Path, seed: int, learner: int = 0) -> Path:
        """Learner 0's run is ``seed<s>``, a fresh learner k's ``seed<s>-restart<k>``."""
        restart = f"-restart{learner}" if learner else ""
        return out / "runs" / self.name / f"seed{seed}{restart}"


def experiments(
    calm_episodes: int = 300, disturbed_episodes: int = 1000, unguided: bool = False
) -> list[Experiment]:
    base = "paper-unguided" if unguided else "paper"
    return [
        Experiment(reward, disturbed, disturbed_episodes if disturbed else calm_episodes, base)
        for disturbed in (False, True)
        for reward in REWARDS
    ]


def run_all(
    out: Path,
    exps: list[Experiment],
    seeds: list[int],
    workers: int | None = 2,
    backend: str = "local",
    learners: int = LEARNERS,
) -> None:
    """Train (or reuse, or continue) every run on ``backend`` (``cdrloa.backend``: ``local``
    worker processes or ``ray`` tasks), ``workers`` at once; then, up to ``learners`` per seed
    in all, a fresh learner for each seed none of whose runs kept a policy meeting its
    targets."""
    if isinstance(learners, bool) or not isinstance(learners, int) or learners < 1:
        raise ConfigError(f"learners = {learners!r} must be an integer >= 1")
    pending = [(e, s) for e in exps for s in seeds]
    for learner in range(learners):
        jobs = [(e.config(s, learner), e.run_dir(out, s, learner)) for e, s in pending]
        _train_all(jobs, workers, backend, f"restart {learner}" if learner else "training")
        met = [meets_targets(read_summary(d / "summary.json")) for _, d in jobs]
        pending = [job for job, ok in zip(pending, met, strict=True) if not ok]
        if not pending:
            break


def _train_all(jobs: list[tuple[TrainConfig, Path]], workers, backend: str, label: str) -> None:
    from ..backend import using_backend

    # longest first so the two workers finish together
    jobs = sorted(jobs, key=lambda j: -j[0].episodes)
    for config, run_dir in jobs:  # before any training: never reuse runs with other settings
        check_same_run(
            run_dir, config, "reproduce", hint="Use another --out, or delete that run directory"
        )
    from tqdm import tqdm

    bar = tqdm(total=len(jobs), unit="run", desc=label)
    try:
        with using_backend(backend, workers) as runner:
            runner.map(train_or_reuse, [c for c, _ in jobs], [d.resolve() for _, d in jobs],
                       on_result=lambda i, r: bar.update(1))  # fmt: skip
    finally:
        bar.close()


def meets_targets(summary: dict) -> bool:
    """The run's kept policy met its targets (what training on past the budget waits for)."""
    return bool(summary.get("selected_meets_targets"))


def learner_runs(
    out: Path, exp: Experiment, seed: int, learners: int = LEARNERS
) -> list[tuple[Path, dict]]:
    """The seed's runs and their summaries in the order they were trained: its first
    learner's, then each further learner's that exists, up to the first whose kept policy
    meets its targets (and ``learners`` in all)."""
    runs = []
    while not runs or (
        len(runs) < learners and (exp.run_dir(out, seed, len(runs)) / "summary.json").exists()
    ):
        run = exp.run_dir(out, seed, len(runs))
        runs.append((run, read_summary(run / "summary.json")))
        if meets_targets(runs[-1][1]):
            break
    return runs


def kept_run(runs: list[tuple[Path, dict]]) -> tuple[Path, dict]:
    """The run whose policy the seed delivers: the last of ``learner_runs`` if it meets its
    targets, else the one with the best verified success (the earliest on a tie)."""
    if meets_targets(runs[-1][1]):
        return runs[-1]
    rates = [summary.get("selected_robust_success_rate") or 0.0 for _, summary in runs]
    return runs[rates.index(max(rates))]


def evaluations(out: Path, exp: Experiment, seed: int) -> list[dict[str, float]]:
    """The evaluation rows of one finished run: exactly those its budget implies (one every
    ``eval_every`` episodes), or ``RunDirectoryError`` naming the file -- an empty, damaged or
    short evaluations.csv would make a report from a partial history."""
    return read_evaluations(exp.run_dir(out, seed), exp.config(seed))


# The check of each final policy: 20 perturbed starts from a stream of their own (the runs
# select their policy on starts drawn with train.SELECTION_TAG, so these are held out).
CHECK_STARTS, CHECK_TAG, CHECK_NOISE = 20, 0xC4EC4, (0.3, 0.2)
CHECK_PASS = 0.8  # share of perturbed starts a final policy must succeed from


def perturbed_starts(n: int = CHECK_STARTS) -> list:
    """The paper scenario from ``n`` starts uniform within +-0.3 m (x, y) and +-0.2 rad."""
    from ..world.scenario import paper_scenario, perturbed_start

    return [perturbed_start(paper_scenario(), np.random.default_rng([i, CHECK_TAG]),
                            *CHECK_NOISE, f"paper-check-{i}")
            for i in range(n)]  # fmt: skip


def perturbed_success(policy_path: Path, exp: Experiment) -> float:
    """Share of the held-out perturbed starts from which the policy succeeds."""
    env = gym.make(ENV_ID, **exp.env)
    try:
        agent = DQN.load(policy_path)
        results = [run_episode(env, agent.predict, seed=0, scenario=sc)
                   for sc in perturbed_starts()]  # fmt: skip
        return float(np.mean([r.success for r in results]))
    finally:
        env.close()


def greedy_episode(policy_path: Path, exp: Experiment) -> EpisodeResult:
    env = gym.make(ENV_ID, **exp.env)
    try:
        agent = DQN.load(policy_path)
        return run_episode(env, agent.predict, seed=0, keep_arrays=True)
    finally:
        env.close()


def baseline_episode(exp: Experiment) -> EpisodeResult:
    env = gym.make(ENV_ID, **exp.env)
    try:
        return run_episode(env, RuleBasedController.from_env(env).predict, seed=0, keep_arrays=True)
    finally:
        env.close()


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
        trained.append(sum(s.get("episodes_trained", s["episodes"]) for _, s in runs))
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
    plot_episode(figures / f"trajectory_{exp.name}.png", trajectory=greedy.trajectory,
                 title=f"DQN, {exp.name} (seed {seed})", **scene)  # fmt: skip
    plot_episode(figures / f"trajectory_{exp.name}_rule_based.png", trajectory=baseline.trajectory,
                 title=f"rule-based controller, {exp.name}", **scene)  # fmt: skip
    controls = greedy.controls
    plot_controls(figures / f"controls_{exp.name}.png", controls[:, 0], controls[:, 1],
                  inner.control_interval, title=f"DQN control sequence, {exp.name}")  # fmt: skip
    env.close()


def learning_curves(path: Path, out: Path, exps: list[Experiment], seeds: list[int]) -> None:
    """Greedy evaluation return over training, median and interquartile band over seeds."""
    band_figure(path, {exp.name: [evaluations(out, exp, s) for s in seeds] for exp in exps})


def band_figure(path: Path, runs: dict[str, list[list[dict]]]) -> None:
    """``runs``: label -> each seed's evaluation rows; greedy return and final distance over
    training, the median over seeds and the interquartile band, one line per label."""
    fig = Figure(figsize=(10, 4))
    axes = fig.subplots(1, 2)
    panels = ((axes[0], "mean_return", "greedy return"),
              (axes[1], "mean_final_distance", "final distance to goal [m]"))  # fmt: skip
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


def reproduce(
    out: str | Path,
    seeds: list[int],
    calm_episodes: int = 300,
    disturbed_episodes: int = 1000,
    workers: int | None = 2,
    backend: str = "local",
    unguided: bool = False,
    learners: int = LEARNERS,
) -> dict[str, dict]:
    """``unguided``: every run on the ``paper-unguided`` preset's exploration (no guide)."""
    out = Path(out)
    if not seeds:
        raise ConfigError("seeds: at least one seed is needed")
    exps = experiments(calm_episodes, disturbed_episodes, unguided)
    run_all(out, exps, seeds, workers, backend, learners)
    return report(out, exps, seeds, learners)
