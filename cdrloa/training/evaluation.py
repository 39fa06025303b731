"""Greedy evaluation of a policy on the environment, with the numbers the paper's claims rest on.

An episode is a *success* when the vessel enters the goal disc at some step and never enters a
collision disc during the episode."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

Policy = Callable[[np.ndarray], int]


@dataclass
class EpisodeResult:
    seed: int | None  # of the reset; None: the env's own stream went on
    episode_return: float
    steps: int
    reached: bool  # entered the goal disc at some step
    collided: bool  # entered a collision disc at some step
    final_distance: float
    path_length: float
    terminal_speed: float  # |u| + |v| at the last step
    drift_fraction: float  # share of steps with |u| < |v|
    first_reach_step: int | None
    first_collision_step: int | None = None
    reward_terms: dict[str, float] = field(default_factory=dict)  # summed over the episode
    trajectory: np.ndarray | None = field(default=None, repr=False)
    controls: np.ndarray | None = field(default=None, repr=False)

    @property
    def success(self) -> bool:
        return self.reached and not self.collided

    def row(self) -> dict:
        """Flat numbers for CSV/Markdown (no arrays)."""
        row = {k: v for k, v in asdict(self).items() if k not in ("trajectory", "controls")}
        terms = row.pop("reward_terms")
        row.update({f"term_{k}": v for k, v in terms.items()})
        row["success"] = self.success
        return row


def run_episode(
    env, policy: Policy, seed: int | None, keep_arrays: bool = False, scenario=None
) -> EpisodeResult:
    """One greedy episode from ``env.reset(seed=seed)``, on ``scenario`` instead of the env's
    own when given."""
    options = {"scenario": scenario} if scenario is not None else None
    obs, info = env.reset(seed=seed, options=options)
    total, steps, reached, collided = 0.0, 0, False, False
    first_reach = first_collision = None
    terms: dict[str, float] = {}
    done = False
    while not done:
        obs, reward, terminated, truncated, info = env.step(policy(obs))
        done = terminated or truncated
        total += reward
        steps += 1
        if info["reached"] and first_reach is None:
            first_reach = steps
        if info["collided"] and first_collision is None:
            first_collision = steps
        reached |= info["reached"]
        collided |= info["collided"]
        for k, v in info["reward_terms"].items():
            terms[k] = terms.get(k, 0.0) + v
    inner = env.unwrapped
    u, v = info["u"], info["v"]
    drift = terms.get("drift", 0.0)
    return EpisodeResult(
        seed=seed,
        episode_return=total,
        steps=steps,
        reached=reached,
        collided=collided,
        final_distance=info["distance_to_goal"],
        path_length=info["path_length"],
        terminal_speed=abs(u) + abs(v),
        drift_fraction=drift / steps,
        first_reach_step=first_reach,
        first_collision_step=first_collision,
        reward_terms=terms,
        trajectory=inner.trajectory.copy() if keep_arrays else None,
        controls=inner.controls.copy() if keep_arrays else None,
    )


def evaluate(
    env, policy: Policy, seeds: Sequence[int], keep_arrays: bool = False
) -> list[EpisodeResult]:
    return [run_episode(env, policy, s, keep_arrays) for s in seeds]


def success_rate(results: Sequence[EpisodeResult]) -> float:
    return float(np.mean([r.success for r in results])) if results else 0.0
