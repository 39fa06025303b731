"""A curriculum over layout difficulty for training on random scenarios: the first episodes
draw short legs with few obstacles, none of them on the straight line, and the layouts grow to
the full generator's (``layouts.random_scenario`` defaults) by the last of the curriculum's
episodes (``layout_generator(level)``; the training env's wrapper that sets the level per
episode is ``cdrloa.training.wrappers.Curriculum``).

Why: with the full layouts from the start, ez-greedy exploration almost never reaches a goal
(1 % of the first 1500 training episodes), so the learner found that backing away from
obstacles is safe long before it learned that going round them pays (README
"Generalisation"). Easy layouts let it learn what the goal is worth first.

The level depends on the episode index only, so a resumed run draws the same layouts."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

import numpy as np

from .layouts import random_scenario
from .scenario import Scenario

FULL_OBSTACLES, FULL_DISTANCE = (2, 5), (8.0, 13.0)  # random_scenario's defaults
EASY_DISTANCE = (4.0, 7.0)


def layout_generator(level: float) -> Callable[[np.random.Generator], Scenario]:
    """The random-layout generator at difficulty ``level`` in [0, 1] (1: the full one)."""
    if not 0.0 <= level <= 1.0:
        raise ValueError(f"curriculum level = {level!r} must be in [0, 1]")
    if level == 1.0:
        return random_scenario
    lo, hi = (round(level * n) for n in FULL_OBSTACLES)
    distance = tuple(e + level * (f - e) for e, f in zip(EASY_DISTANCE, FULL_DISTANCE, strict=True))
    return partial(
        random_scenario,
        n_obstacles=(lo, hi),
        goal_distance=distance,
        blocking=int(level >= 0.5),
        name="curriculum",
    )
