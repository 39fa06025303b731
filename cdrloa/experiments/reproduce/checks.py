"""The held-out checks of each seed's kept policy: the greedy episode on the paper scenario,
success from 20 perturbed starts of a stream of their own, and the rule-based baseline."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np

from ... import ENV_ID
from ...agent import DQN
from ...control.rule_based import RuleBasedController
from ...training.evaluation import EpisodeResult, run_episode
from .plan import Experiment

# The check of each final policy: 20 perturbed starts from a stream of their own (the runs
# select their policy on starts drawn with train.SELECTION_TAG, so these are held out).
CHECK_STARTS, CHECK_TAG, CHECK_NOISE = 20, 0xC4EC4, (0.3, 0.2)
CHECK_PASS = 0.8  # share of perturbed starts a final policy must succeed from


def perturbed_starts(n: int = CHECK_STARTS) -> list:
    """The paper scenario from ``n`` starts uniform within +-0.3 m (x, y) and +-0.2 rad."""
    from ...world.scenario import paper_scenario, perturbed_start

    return [
        perturbed_start(
            paper_scenario(),
            np.random.default_rng([i, CHECK_TAG]),
            *CHECK_NOISE,
            f"paper-check-{i}",
        )
        for i in range(n)
    ]


def perturbed_success(policy_path: Path, exp: Experiment) -> float:
    """Share of the held-out perturbed starts from which the policy succeeds."""
    env = gym.make(ENV_ID, **exp.env)
    try:
        agent = DQN.load(policy_path)
        results = [
            run_episode(env, agent.predict, seed=0, scenario=sc) for sc in perturbed_starts()
        ]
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
