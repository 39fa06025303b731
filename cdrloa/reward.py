"""The paper's avoidance reward (eqs. 27-31, 35, 36) as weighted, separately reported terms.

Each term is an unsigned feature of the state after the step; its weight carries the sign:

- ``distance`` = distance to the goal [m] (eq. 27), weight -1.5;
- ``obstacles`` = 1 when the vessel is inside any collision disc (eq. 28), weight -30;
- ``end`` = 1 / (|u| + |v|) inside the goal disc (eq. 29), weight +30. The division is guarded:
  the speed is floored at ``end_speed_floor`` (default 0.1 m/s, so the term is at most 10 and a
  vessel at rest on the goal earns 300 per step instead of infinity);
- ``drift`` = 1 when |u| < |v| (eq. 30), weight -3.

``basic`` (eq. 35) uses distance and obstacles, ``end_enhancement`` (eq. 36) adds end, and
``comprehensive`` (eq. 31) adds drift.

Not in the paper, for policies meant to generalise (``goal``, used with the episode ending at
the goal and at a collision):

- ``goal`` = 1 inside the goal disc, weight +10;
- ``progress`` = potential-based shaping (Ng, Harada & Russell 1999) with potential
  Phi = -distance: ``d(s) - gamma_s * d(s')``, and Phi = 0 at a terminal state, so the term is
  ``d(s)`` on the step that ends the episode. It telescopes: over any episode it sums to
  ``d(s_0)`` minus a discounted nothing, so with ``gamma_s`` equal to the learner's discount the
  optimal policy of the other terms is unchanged -- it only tells the learner early which way is
  forward. Weight +1 (per metre of progress).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

PAPER_TERMS = ("distance", "obstacles", "end", "drift")
SHAPING_TERMS = ("goal", "progress")  # reported only by rewards that weight them
TERMS = (*PAPER_TERMS, *SHAPING_TERMS)
PRESETS: dict[str, dict[str, float]] = {
    "basic": {"distance": -1.5, "obstacles": -30.0},
    "end_enhancement": {"distance": -1.5, "obstacles": -30.0, "end": 30.0},
    "comprehensive": {"distance": -1.5, "obstacles": -30.0, "end": 30.0, "drift": -3.0},
    "goal": {"obstacles": -10.0, "goal": 10.0, "progress": 1.0},
}


@dataclass(frozen=True)
class Reward:
    name: str
    weights: Mapping[str, float] = field(default_factory=dict)
    end_speed_floor: float = 0.1
    shaping_gamma: float = 1.0  # gamma_s of the progress term: the learner's discount

    @property
    def term_names(self) -> tuple[str, ...]:
        """The terms ``terms`` reports: the paper's four, and the shaping ones it weights."""
        return (*PAPER_TERMS, *(t for t in SHAPING_TERMS if t in self.weights))

    def terms(
        self,
        distance: float,
        collided: bool,
        in_goal: bool,
        u: float,
        v: float,
        *,
        previous_distance: float | None = None,
        terminal: bool = False,
    ) -> dict[str, float]:
        """The terms of one step; ``previous_distance`` (before the step) and ``terminal`` (the
        step ends the episode) matter only to ``progress``."""
        speed = abs(u) + abs(v)
        terms = {
            "distance": distance,
            "obstacles": 1.0 if collided else 0.0,
            "end": 1.0 / max(speed, self.end_speed_floor) if in_goal else 0.0,
            "drift": 1.0 if abs(u) < abs(v) else 0.0,
        }
        if "goal" in self.weights:
            terms["goal"] = 1.0 if in_goal else 0.0
        if "progress" in self.weights:
            if previous_distance is None:
                raise ValueError("the progress term needs previous_distance")
            after = 0.0 if terminal else self.shaping_gamma * distance
            terms["progress"] = previous_distance - after
        return terms

    def total(self, terms: Mapping[str, float]) -> float:
        return sum(w * terms[name] for name, w in self.weights.items())


def make_reward(
    name: str = "basic",
    weights: Mapping[str, float] | None = None,
    end_speed_floor: float = 0.1,
    shaping_gamma: float = 1.0,
) -> Reward:
    """A preset by name, with optional per-term weight overrides (a term may be added)."""
    if name not in PRESETS:
        raise ValueError(f"reward = {name!r} is not one of {sorted(PRESETS)}")
    merged = dict(PRESETS[name])
    if weights is not None and not isinstance(weights, Mapping):
        raise ValueError(f"reward_weights = {weights!r} must be a mapping of term -> weight")
    for term, weight in (weights or {}).items():
        if term not in TERMS:
            raise ValueError(f"reward weight {term!r} is not a reward term; terms are {TERMS}")
        try:
            number = float(weight)
        except (TypeError, ValueError):
            raise ValueError(f"reward weight {term} = {weight!r} is not a number") from None
        if not math.isfinite(number):
            raise ValueError(f"reward weight {term} = {weight!r} must be finite")
        merged[term] = number
    if not (math.isfinite(end_speed_floor) and end_speed_floor > 0):
        raise ValueError(f"end_speed_floor = {end_speed_floor!r} must be positive and finite")
    if isinstance(shaping_gamma, bool) or not (
        isinstance(shaping_gamma, int | float) and 0.0 <= shaping_gamma <= 1.0
    ):
        raise ValueError(f"shaping_gamma = {shaping_gamma!r} must be a number in [0, 1]")
    return Reward(name, merged, end_speed_floor, float(shaping_gamma))
