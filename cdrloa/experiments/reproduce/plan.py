"""The experiments of the reproduction and where their runs are: ``Experiment`` (a reward,
calm or disturbed, its budget and preset), the learners of each seed (``learner_runs``,
``kept_run``) and the runs' histories (``evaluations``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ...training.config import TrainConfig
from ...training.presets import preset
from ...training.rundir import SUMMARY, read_evaluations, read_summary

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
            name=self.name,
            episodes=self.episodes,
            seed=seed + learner * LEARNER_SEED_STRIDE,
            env=self.env,
            verification_starts=VERIFICATION_STARTS,
            selection_target=VERIFIED_TARGET,
            extra_episodes=self.episodes,
        )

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
        len(runs) < learners and (exp.run_dir(out, seed, len(runs)) / SUMMARY).exists()
    ):
        run = exp.run_dir(out, seed, len(runs))
        runs.append((run, read_summary(run / SUMMARY)))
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
