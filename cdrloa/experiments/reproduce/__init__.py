"""The paper's §5 experiments, re-run: three reward functions, with and without disturbance,
over several seeds, with figures, a results table and the paper's qualitative claims checked.

Layout of ``OUT``: ``runs/<experiment>/seed<k>/`` (one training run each, resumable),
``figures/``, ``results.md``, ``results.csv``."""

from __future__ import annotations

from pathlib import Path

from ...training.config import ConfigError
from .checks import CHECK_PASS, perturbed_starts, perturbed_success
from .plan import (
    LEARNER_SEED_STRIDE,
    LEARNERS,
    REWARDS,
    VERIFICATION_STARTS,
    VERIFIED_TARGET,
    Experiment,
    evaluations,
    experiments,
    kept_run,
    learner_runs,
    meets_targets,
)
from .report import band_figure, claims, report, summarise
from .runs import run_all

__all__ = [
    "CHECK_PASS",
    "LEARNERS",
    "LEARNER_SEED_STRIDE",
    "REWARDS",
    "VERIFICATION_STARTS",
    "VERIFIED_TARGET",
    "Experiment",
    "band_figure",
    "claims",
    "evaluations",
    "experiments",
    "kept_run",
    "learner_runs",
    "meets_targets",
    "perturbed_starts",
    "perturbed_success",
    "report",
    "reproduce",
    "run_all",
    "summarise",
]


def reproduce(
    out: str | Path,
    seeds: list[int],
    calm_episodes: int = 300,
    disturbed_episodes: int = 1000,
    workers: int | None = 2,
    backend: str = "local",
    unguided: bool = False,
    learners: int = LEARNERS,
    progress: bool = True,
) -> dict[str, dict]:
    """``unguided``: every run on the ``paper-unguided`` preset's exploration (no guide);
    ``progress``: a progress bar per round of training."""
    out = Path(out)
    if not seeds:
        raise ConfigError("seeds: at least one seed is needed")
    exps = experiments(calm_episodes, disturbed_episodes, unguided)
    run_all(out, exps, seeds, workers, backend, learners, progress=progress)
    return report(out, exps, seeds, learners)
