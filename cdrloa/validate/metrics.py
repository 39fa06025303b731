"""Per-episode metrics from an ``EpisodeTrace`` and their aggregation with Wilson intervals.

Outcomes follow the training code's evaluation (``cdrloa.training.evaluation``): the start
state is not judged; an episode is a *success* when the vessel enters the goal disc at some step
and never enters a collision disc, a *collision* when it enters one at any step, and a *timeout*
when it does neither. For a policy whose mission ends at the goal (metadata ``ends_at_goal``:
trained with the episode ending there) the episode is judged up to its first entry into the goal
disc.

A collision ends the mission too: every metric of a collision episode (path length, steps,
minimum clearance, final distance, terminal speed, drift share) is measured up to and including
the control instant of its first contact, never over what the simulation did after it (the
vessel would have stopped, or sunk). ``time_to_contact`` says when that was.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from ..cosim.trace import EpisodeTrace
from ..util.stats import wilson_interval


@dataclass(frozen=True)
class EpisodeMetrics:
    scenario: str
    success: bool
    collision: bool
    timeout: bool
    time_to_goal: float  # s to first entering the goal disc; nan when never
    path_length: float  # m
    min_clearance: float  # m to the nearest collision boundary (negative: inside one)
    final_distance: float  # m to the goal at the end (at the first contact for a collision)
    terminal_speed: float  # |u| + |v| at the end, m/s
    drift_share: float  # share of steps ending with |u| < |v|
    steps: int  # control steps judged (up to the first contact, or the goal: ``until_goal``)
    time_to_contact: float = math.nan  # s to the first contact with a collision disc; nan: none

    def row(self) -> dict:
        return asdict(self)


def episode_metrics(
    trace: EpisodeTrace, scenario: str, control_interval: float, *, until_goal: bool = False
) -> EpisodeMetrics:
    """``until_goal``: the mission ends on entering the goal disc (a policy trained with the
    episode ending there), so the episode is judged up to that step."""
    if until_goal and trace.reached[1:].any():
        trace = trace.until(int(np.argmax(trace.reached[1:])) + 1)
    contact = int(np.argmax(trace.collided[1:])) + 1 if trace.collided[1:].any() else None
    if contact is not None:  # the mission ends at the first contact
        trace = trace.until(contact)
    judged = slice(1, None)  # states after each step
    reached, collided = trace.reached[judged], trace.collided[judged]
    first = int(np.argmax(reached)) + 1 if reached.any() else None
    xy = trace.states[:, :2]
    u, v = trace.states[judged, 3], trace.states[judged, 4]
    success = bool(reached.any() and not collided.any())
    collision = bool(collided.any())
    return EpisodeMetrics(
        scenario=scenario,
        success=success,
        collision=collision,
        timeout=not success and not collision,
        time_to_goal=first * control_interval if first is not None else math.nan,
        time_to_contact=contact * control_interval if contact is not None else math.nan,
        path_length=float(np.sum(np.hypot(*np.diff(xy, axis=0).T))),
        min_clearance=float(np.min(trace.min_clearance)),
        final_distance=float(trace.distance_to_goal[-1]),
        terminal_speed=float(abs(u[-1]) + abs(v[-1])),
        drift_share=float(np.mean(np.abs(u) < np.abs(v))),
        steps=len(trace.actions),
    )


def counted(n: int, noun: str, plural: str | None = None) -> str:
    """``1 episode``, ``2 episodes``: a count with its noun in the right number."""
    if n == 1:
        return f"1 {noun}"
    return f"{n} {plural or (noun + 'es' if noun.endswith('s') else noun + 's')}"


@dataclass(frozen=True)
class Rate:
    """A proportion with its Wilson 95 % score interval."""

    successes: int
    n: int

    @property
    def value(self) -> float:
        return self.successes / self.n if self.n else math.nan

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.n)

    def as_dict(self) -> dict:
        lo, hi = self.interval
        return {"rate": self.value, "count": self.successes, "n": self.n, "ci95": [lo, hi]}


def aggregate(episodes: list[EpisodeMetrics]) -> dict:
    """Rates with intervals, and the medians of the continuous metrics."""
    n = len(episodes)

    def rate(attr: str) -> dict:
        return Rate(sum(getattr(e, attr) for e in episodes), n).as_dict()

    def median(attr: str, only_success: bool = False) -> float:
        values = [getattr(e, attr) for e in episodes if e.success or not only_success]
        values = [x for x in values if not math.isnan(x)]
        return float(np.median(values)) if values else math.nan

    return {
        "episodes": n,
        "success": rate("success"),
        "collision": rate("collision"),
        "timeout": rate("timeout"),
        "median_time_to_goal_s": median("time_to_goal", only_success=True),
        "median_path_length_m": median("path_length", only_success=True),
        "median_min_clearance_m": median("min_clearance"),
        "worst_min_clearance_m": min((e.min_clearance for e in episodes), default=math.nan),
        "median_terminal_speed": median("terminal_speed"),
        "mean_drift_share": float(np.mean([e.drift_share for e in episodes])) if n else math.nan,
    }
