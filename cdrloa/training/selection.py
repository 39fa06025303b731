"""Policy selection: which of the policies a run saw at its evaluations it keeps as
``policy.pt`` (see ``PolicySelector``)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..util.atomic import write_bytes_atomic
from ..world.scenario import perturbed_start
from .config import TrainConfig
from .evaluation import evaluate, run_episode
from .rundir import BEST_POLICY, CHECKPOINT, RunDirectoryError
from .wrappers import fixed_scenario

if TYPE_CHECKING:
    import gymnasium as gym

    from ..agent import DQN

# Separate the selection and verification episodes' start perturbations from every other
# random stream (and from each other).
SELECTION_TAG = 0x5E1EC7
VERIFICATION_TAG = 0x7E21F1


class PolicySelector:
    """Keeps the best policy seen at the evaluations: the evaluation's success rate first, the
    selection episodes' success rate second and their mean return third, the earlier evaluation
    on a tie. With ``verification_starts``, the second and third are over the selection and
    verification starts together for a policy that was verified (its evaluation succeeded and
    its selection episodes scored as well as the kept policy's), else over the selection
    starts. ``best_policy.pt`` is rewritten whenever it improves, and every checkpoint carries
    a copy (``attachments``), so a resumed run restores the best policy of the evaluations the
    checkpoint covers, which it recomputes from evaluations.csv."""

    def __init__(self, config: TrainConfig, run_dir: Path, evaluations: list[dict]):
        self.config, self.best_path = config, run_dir / BEST_POLICY
        self.best_score, self.best_episode, self.best_row = (-math.inf,) * 3, None, {}
        for row in evaluations:
            self._consider(row)
        self._scenarios = self._perturbed_starts(config.selection_seeds, SELECTION_TAG, "start")
        self._verification = self._perturbed_starts(
            range(config.verification_starts), VERIFICATION_TAG, "verify"
        )

    def attachments(self) -> dict[str, bytes]:
        return {"best_policy": self.best_path.read_bytes()} if self.best_path.exists() else {}

    def restore(self, attachments: dict[str, bytes]) -> None:
        """The best policy as of the checkpoint (a later one may have been written since)."""
        if "best_policy" in attachments:
            write_bytes_atomic(self.best_path, attachments["best_policy"])
        elif self.best_episode is not None:
            raise RunDirectoryError(
                f"{self.best_path.parent / CHECKPOINT} does not carry the best policy of "
                f"the evaluations it covers (episode {self.best_episode}); start the run again"
            )

    def robust(self) -> bool:
        """The kept policy meets the run's targets: its evaluation ``success_threshold``, its
        selection episodes ``selection_target``."""
        if not self.best_row:  # no evaluation: nothing was measured, nothing is met
            return False
        success, selection, _ = self.best_score
        c = self.config
        return success >= c.success_threshold and selection >= c.selection_target

    def _score(self, row: dict) -> tuple[float, float, float]:
        judged = "robust" if self.config.verification_starts else "selection"
        return (row["success_rate"], row[f"{judged}_success_rate"], row[f"{judged}_mean_return"])

    def _consider(self, row: dict) -> bool:
        score = self._score(row)
        if score > self.best_score:
            self.best_score, self.best_episode, self.best_row = score, int(row["episode"]), row
            return True
        return False

    def _perturbed_starts(self, seeds, tag: int, label: str) -> list | None:
        """One start-perturbed copy of the run's fixed scenario per seed, drawn from the
        stream ``tag``; None when the episodes start as the scenario says."""
        position, heading = self.config.selection_start_noise
        if position == 0 and heading == 0:
            return None
        base = fixed_scenario(self.config, "selection_start_noise")
        return [
            perturbed_start(
                base,
                np.random.default_rng([seed, tag]),
                position,
                heading,
                f"{base.name}-{label}-{seed}",
            )
            for seed in seeds
        ]

    def evaluate(self, agent: DQN, env: gym.Env, ev: dict, results) -> dict[str, float]:
        """The selection columns of evaluation row ``ev`` (whose episodes are ``results``);
        saves the policy when it is the best so far."""
        seeds = self.config.selection_seeds
        if self._scenarios is None and list(seeds) == list(self.config.eval_seeds):
            chosen = results  # the evaluation's own episodes
        elif self._scenarios is None:
            chosen = evaluate(env, agent.predict, seeds)
        else:
            chosen = [
                run_episode(env, agent.predict, seed, scenario=sc)
                for seed, sc in zip(seeds, self._scenarios, strict=True)
            ]
        row = {
            "selection_success_rate": float(np.mean([r.success for r in chosen])),
            "selection_mean_return": float(np.mean([r.episode_return for r in chosen])),
        }
        if self.config.verification_starts:
            screen = (ev["success_rate"], row["selection_success_rate"])
            if screen[0] >= self.config.success_threshold and screen >= self.best_score[:2]:
                chosen = chosen + [
                    run_episode(env, agent.predict, seed, scenario=sc)
                    for seed, sc in enumerate(self._verification)
                ]
            row["robust_starts"] = len(chosen)
            row["robust_success_rate"] = float(np.mean([r.success for r in chosen]))
            row["robust_mean_return"] = float(np.mean([r.episode_return for r in chosen]))
        if self._consider({**ev, **row}):
            agent.save(self.best_path)
        return row
