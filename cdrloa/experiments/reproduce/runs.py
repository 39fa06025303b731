"""Training the reproduction's runs (or reusing, or continuing them) on an execution backend,
with fresh learners for the seeds whose runs kept no policy meeting its targets."""

from __future__ import annotations

from pathlib import Path

from ...training.config import ConfigError, TrainConfig
from ...training.rundir import SUMMARY, check_same_run, read_summary
from ...training.train import train_or_reuse
from .plan import LEARNERS, Experiment, meets_targets


def run_all(
    out: Path,
    exps: list[Experiment],
    seeds: list[int],
    workers: int | None = 2,
    backend: str = "local",
    learners: int = LEARNERS,
    *,
    progress: bool = True,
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
        label = f"restart {learner}" if learner else "training"
        _train_all(jobs, workers, backend, label, progress)
        met = [meets_targets(read_summary(d / SUMMARY)) for _, d in jobs]
        pending = [job for job, ok in zip(pending, met, strict=True) if not ok]
        if not pending:
            break


def _train_all(
    jobs: list[tuple[TrainConfig, Path]], workers, backend: str, label: str, progress: bool = True
) -> None:
    from ...backend import using_backend

    # longest first so the two workers finish together
    jobs = sorted(jobs, key=lambda j: -j[0].episodes)
    for config, run_dir in jobs:  # before any training: never reuse runs with other settings
        check_same_run(
            run_dir, config, "reproduce", hint="Use another --out, or delete that run directory"
        )
    from tqdm import tqdm

    bar = tqdm(total=len(jobs), unit="run", desc=label, disable=not progress)
    try:
        with using_backend(backend, workers) as runner:
            runner.map(
                train_or_reuse,
                [c for c, _ in jobs],
                [d.resolve() for _, d in jobs],
                on_result=lambda i, r: bar.update(1),
            )
    finally:
        bar.close()
