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
- ``time`` = 1 every step, weight -0.1: hovering clear of the obstacles is not free;
- ``progress`` = ``d(s) - gamma_s * d(s')``: potential-based shaping (Ng, Harada & Russell 1999)
  with potential -distance. With ``gamma_s`` = 1 (the default) an episode's progress sums to
  ``d(s_0) - d(s_T)``, the distance made good, so a collision or a timeout far from the goal
  earns less than reaching it. For a learner discounting by gamma < 1 it is a small distance
  cost, ``(1 - gamma) * d(s')`` per step, plus the exact shaping ``d(s) - gamma * d(s')`` of that
  cost, which leaves its optimum unchanged: the signal comes at once instead of when the goal
  is reached. (``gamma_s`` = gamma would shape
  the goal and collision terms alone; measured, that left the learner without direction until
  it first reached the goal, which ez-greedy exploration hardly ever does: README
  "Generalisation".) Weight +1 per metre;
- ``clearance`` = ``p(s) - gamma_s * p(s')``, the same shaping with the proximity
  ``p = max(0, 1 - clearance / PROXIMITY_RANGE)`` (clearance to the nearest collision disc), so
  closing in on an obstacle costs before the collision does. Weight +2.

Not in any preset, added by ``reward_weights``:

- ``proximity`` = ``p(s')`` itself, every step. Not potential-based, so unlike ``clearance`` it
  changes which policy is best: passing close to an obstacle costs for as long as it lasts,
  not only on the way in. A negative weight buys margin at the price of detours.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

from ..util import checks

PAPER_TERMS = ("distance", "obstacles", "end", "drift")
# reported only by rewards that weight them
SHAPING_TERMS = ("goal", "time", "progress", "clearance", "proximity")
PROXIMITY_RANGE = 1.5  # m of clearance within which the clearance term sees an obstacle
TERMS = (*PAPER_TERMS, *SHAPING_TERMS)
PRESETS: dict[str, dict[str, float]] = {
    "basic": {"distance": -1.5, "obstacles": -30.0},
    "end_enhancement": {"distance": -1.5, "obstacles": -30.0, "end": 30.0},
    "comprehensive": {"distance": -1.5, "obstacles": -30.0, "end": 30.0, "drift": -3.0},
    "goal": {"obstacles": -10.0, "goal": 10.0, "time": -0.1, "progress": 1.0, "clearance": 2.0},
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
        clearance: float = math.inf,
        previous: tuple[float, float] | None = None,
    ) -> dict[str, float]:
        """The terms of one step; ``clearance`` (after it) and ``previous`` = (distance,
        clearance) before it matter only to the shaping terms."""
        speed = abs(u) + abs(v)
        terms = {
            "distance": distance,
            "obstacles": 1.0 if collided else 0.0,
            "end": 1.0 / max(speed, self.end_speed_floor) if in_goal else 0.0,
            "drift": 1.0 if abs(u) < abs(v) else 0.0,
        }
        if "goal" in self.weights:
            terms["goal"] = 1.0 if in_goal else 0.0
        if "time" in self.weights:
            terms["time"] = 1.0
        if "proximity" in self.weights:
            terms["proximity"] = proximity(clearance)
        shaped = {"progress": distance, "clearance": proximity(clearance)}
        for name, after in shaped.items():
            if name in self.weights:
                if previous is None:
                    raise ValueError(f"the {name} term needs the previous distance and clearance")
                before = previous[0] if name == "progress" else proximity(previous[1])
                terms[name] = before - self.shaping_gamma * after
        return terms

    def total(self, terms: Mapping[str, float]) -> float:
        return sum(w * terms[name] for name, w in self.weights.items())


def proximity(clearance: float) -> float:
    """1 at a collision disc, falling linearly to 0 at ``PROXIMITY_RANGE`` m clear of it."""
    return min(1.0, max(0.0, 1.0 - clearance / PROXIMITY_RANGE))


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
        merged[term] = checks.number(f"reward weight {term}", weight)
    end_speed_floor = checks.positive("end_speed_floor", end_speed_floor)
    gamma = checks.number("shaping_gamma", shaping_gamma)
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"shaping_gamma = {shaping_gamma!r} must be in [0, 1]")
    return Reward(name, merged, end_speed_floor, gamma)
