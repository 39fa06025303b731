"""Layouts drawn per episode: the random generator, its planner-certified variant and the
certification's statistics, and ``resolve_scenario``, which turns a config value ("paper",
"random", "certified", a file, a ``Scenario`` or a callable) into a scenario or a generator.

Every generator is deterministic in its ``np.random.Generator``: the same state gives the same
layout. Bad arguments raise ``ScenarioError`` naming them, before anything is drawn."""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from numbers import Integral
from pathlib import Path

import numpy as np

from ..util import checks
from . import planner
from .scenario import (
    CLEARANCE_MARGIN,
    GOAL_TOLERANCE,
    OBSTACLE_RADIUS,
    SUFFIXES,
    Obstacle,
    Scenario,
    ScenarioError,
    load_scenario,
    paper_scenario,
)

# How many rejected candidates in a row make random_scenario give up on a layout and redraw it.
_PATIENCE = 100


def random_scenario(
    rng: np.random.Generator,
    *,
    n_obstacles: tuple[int, int] = (2, 5),
    goal_distance: tuple[float, float] = (8.0, 13.0),
    start_clearance: float = 2.5,
    goal_clearance: float = 2.0,
    min_gap: float = 0.5,
    max_tries: int = 1000,
    random_heading: bool = False,
    radius: float = OBSTACLE_RADIUS,
    along: tuple[float, float] = (0.2, 0.85),
    lateral: float = 4.0,
    blocking: int = 1,
    name: str = "random",
) -> Scenario:
    """Draw a layout from ``rng``; the same generator state always gives the same scenario.

    Rules:

    - start at the origin with psi = 0 (uniform in [-pi, pi) if ``random_heading``);
    - goal in the first quadrant: bearing uniform in [0, pi/2], distance uniform in
      ``goal_distance``;
    - obstacle count uniform in ``n_obstacles`` (both ends included), all of ``radius``;
    - each obstacle centre is drawn in the band around the start->goal segment, uniform along
      it at ``along`` (fractions of its length) and within ``+-lateral`` m across it, so that it
      matters for the route. The first ``blocking`` obstacles are drawn within half a collision
      distance of the line: their discs cut it, so the straight run is always blocked;
    - a candidate is rejected unless its collision disc stays ``start_clearance`` m from the
      start and ``goal_clearance`` m from the goal, and ``min_gap`` m from every other
      collision disc (centre distance >= sum of collision distances + min_gap). Disjoint discs
      cannot enclose a region, so the free space stays connected and every scenario is
      solvable; ``min_gap`` is the narrowest channel between two obstacles. A negative
      ``min_gap`` allows that much overlap (walls);
    - after ``_PATIENCE`` rejections in a row the layout is discarded whole (goal and count
      included) and drawn again, so crowded draws (5 obstacles on a short leg) are somewhat
      rarer than uniform. ``max_tries`` bounds the candidates drawn in total; running out raises
      ``ScenarioError``.

    The defaults leave ample room: ~50 candidates on average, never more than 850 in 20 000 seeds.
    """
    lo, hi = n_obstacles
    if not all(isinstance(k, Integral) and not isinstance(k, bool) for k in (lo, hi)) or not (
        0 <= lo <= hi
    ):
        raise ScenarioError(f"n_obstacles = {n_obstacles!r} must be integers 0 <= lo <= hi")
    d_lo, d_hi = (checks.number("goal_distance", d, error=ScenarioError) for d in goal_distance)
    if not GOAL_TOLERANCE < d_lo <= d_hi:
        raise ScenarioError(
            f"goal_distance = {goal_distance!r} must satisfy {GOAL_TOLERANCE} < lo <= hi"
        )
    a_lo, a_hi = (checks.number("along", a, error=ScenarioError) for a in along)
    if not 0.0 <= a_lo <= a_hi <= 1.0:
        raise ScenarioError(f"along = {along!r} must satisfy 0 <= lo <= hi <= 1")
    for label, value in (("start_clearance", start_clearance), ("goal_clearance", goal_clearance)):
        if checks.number(label, value, error=ScenarioError) < CLEARANCE_MARGIN:
            raise ScenarioError(f"{label} = {value!r} must be >= {CLEARANCE_MARGIN}")
    if checks.number("radius", radius, error=ScenarioError) <= 0:
        raise ScenarioError(f"radius = {radius!r} must be positive")
    if checks.number("lateral", lateral, error=ScenarioError) < 0:
        raise ScenarioError(f"lateral = {lateral!r} must be >= 0")
    checks.number("min_gap", min_gap, error=ScenarioError)
    if isinstance(max_tries, bool) or not isinstance(max_tries, Integral) or max_tries < 1:
        raise ScenarioError(f"max_tries = {max_tries!r} must be a positive integer")

    cd = 2.0 * radius
    tries = 0
    best = 0
    while True:
        psi = float(rng.uniform(-math.pi, math.pi)) if random_heading else 0.0
        distance = float(rng.uniform(d_lo, d_hi))
        bearing = float(rng.uniform(0.0, math.pi / 2))
        ax, ay = math.cos(bearing), math.sin(bearing)  # unit vector start->goal; normal (-ay, ax)
        goal = (distance * ax, distance * ay)
        n = int(rng.integers(lo, hi, endpoint=True))
        centres: list[tuple[float, float]] = []
        rejected = 0
        while len(centres) < n and rejected < _PATIENCE:
            if tries >= max_tries:
                raise ScenarioError(
                    f"random_scenario: no layout found within max_tries = {max_tries} candidate "
                    f"obstacles (best: {best} of the drawn count placed; last draw wanted {n} "
                    f"with goal_distance {distance:.2f} m). Relax n_obstacles = {n_obstacles}, "
                    f"start_clearance = {start_clearance}, goal_clearance = {goal_clearance}, "
                    f"min_gap = {min_gap} or widen lateral = {lateral}, or raise max_tries"
                )
            tries += 1
            width = 0.5 * cd if len(centres) < blocking else lateral
            t = rng.uniform(a_lo, a_hi) * distance
            off = rng.uniform(-width, width)
            c = (t * ax - off * ay, t * ay + off * ax)
            if (
                math.hypot(*c) >= cd + start_clearance
                and math.dist(c, goal) >= cd + goal_clearance
                and all(math.dist(c, other) >= 2 * cd + min_gap for other in centres)
            ):
                centres.append(c)
                best = max(best, len(centres))
                rejected = 0
            else:
                rejected += 1
        if len(centres) == n:
            return Scenario(
                name=name,
                start=(0.0, 0.0, psi),
                goal=goal,
                obstacles=tuple(Obstacle(x, y, float(radius)) for x, y in centres),
            )


# How many candidates certified_random_scenario draws before it gives up.
CERTIFY_MAX_DRAWS = 1000


def certified_random_scenario(
    rng: np.random.Generator,
    *,
    margin: float | None = None,
    max_path_length: float | None = None,
    max_draws: int = CERTIFY_MAX_DRAWS,
    name: str = "certified",
    **random_scenario_kwargs,
) -> Scenario:
    """The first of successive ``random_scenario(rng, ...)`` draws that ``cdrloa.world.planner``
    certifies: a path keeps ``margin`` m outside every collision disc (default
    ``planner.DEFAULT_MARGIN``) and is at most ``max_path_length`` m long (default
    ``planner.DEFAULT_MAX_PATH_LENGTH``, what the vessel covers in an episode).

    Deterministic like ``random_scenario``: the same generator state gives the same scenario,
    and a stream of them is the certifiable subsequence of the same stream of random layouts.
    Raises ``ScenarioError`` after ``max_draws`` rejected candidates in a row, with their counts
    by reason.
    """
    if isinstance(max_draws, bool) or not isinstance(max_draws, Integral) or max_draws < 1:
        raise ScenarioError(f"max_draws = {max_draws!r} must be a positive integer")
    certify = _certifier(margin, max_path_length)
    rejected: dict[str, int] = {}
    for _ in range(max_draws):
        candidate = random_scenario(rng, name=name, **random_scenario_kwargs)
        plan = certify(candidate)
        if plan.solvable:
            return candidate
        rejected[plan.status] = rejected.get(plan.status, 0) + 1
    counts = ", ".join(f"{k}: {v}" for k, v in sorted(rejected.items()))
    raise ScenarioError(
        f"certified_random_scenario: none of {max_draws} candidates certified ({counts}; last: "
        f"{plan.reason}). Relax margin, raise max_path_length or max_draws, or change the "
        "random_scenario arguments"
    )


@dataclass(frozen=True)
class CertificationStats:
    """What certifying ``drawn`` random candidates gave: how many passed, why the rest failed
    (``Plan.status`` of ``cdrloa.world.planner``), and the planner's time."""

    drawn: int
    certified: int
    no_path: int
    too_long: int
    start_blocked: int
    seconds: float  # planning time (wall clock) over all candidates, drawing excluded
    cpu_seconds: float  # the same in this thread's CPU time: what other processes do not touch

    @property
    def rejected(self) -> int:
        return self.drawn - self.certified

    @property
    def rejection_rate(self) -> float:
        return self.rejected / self.drawn

    @property
    def ms_per_certification(self) -> float:
        return 1e3 * self.seconds / self.drawn

    @property
    def cpu_ms_per_certification(self) -> float:
        return 1e3 * self.cpu_seconds / self.drawn


def certification_stats(
    rng: np.random.Generator,
    n: int,
    *,
    margin: float | None = None,
    max_path_length: float | None = None,
    **random_scenario_kwargs,
) -> CertificationStats:
    """Draw ``n`` ``random_scenario`` candidates from ``rng`` and certify each, as
    ``certified_random_scenario`` would (same arguments); count the verdicts and time them."""
    if isinstance(n, bool) or not isinstance(n, Integral) or n < 1:
        raise ScenarioError(f"n = {n!r} must be a positive integer")
    certify = _certifier(margin, max_path_length)
    counts = {"ok": 0, "no_path": 0, "too_long": 0, "start_blocked": 0}
    seconds = cpu_seconds = 0.0
    for _ in range(n):
        candidate = random_scenario(rng, **random_scenario_kwargs)
        t0, c0 = time.perf_counter(), time.thread_time()
        plan = certify(candidate)
        seconds += time.perf_counter() - t0
        cpu_seconds += time.thread_time() - c0
        counts[plan.status] += 1
    return CertificationStats(
        drawn=n,
        certified=counts["ok"],
        no_path=counts["no_path"],
        too_long=counts["too_long"],
        start_blocked=counts["start_blocked"],
        seconds=seconds,
        cpu_seconds=cpu_seconds,
    )


def _certifier(margin: float | None, max_path_length: float | None):
    """``scenario -> Plan`` with the planner's defaults for the arguments left None; the
    arguments are checked now, before any candidate is drawn."""
    margin, max_path_length = planner.check_limits(
        planner.DEFAULT_MARGIN if margin is None else margin,
        planner.DEFAULT_MAX_PATH_LENGTH if max_path_length is None else max_path_length,
    )

    def certify(scenario: Scenario):
        return planner.plan_path(scenario, margin=margin, max_path_length=max_path_length)

    return certify


def resolve_scenario(spec: object) -> Scenario | Callable[[np.random.Generator], Scenario]:
    """Turn a config value into a scenario or a per-episode generator ``rng -> Scenario``.

    ``"paper"`` -> ``paper_scenario()``; ``"random"`` -> ``random_scenario`` (call it with the
    env's ``np_random`` each reset); ``"certified"`` -> ``certified_random_scenario`` (likewise);
    a path ending in ``.toml``/``.json`` -> ``load_scenario``; a ``Scenario`` -> itself; a
    callable -> itself (a custom generator).
    """
    if isinstance(spec, Scenario):
        return spec
    if isinstance(spec, str) and spec == "paper":
        return paper_scenario()
    if isinstance(spec, str) and spec == "random":
        return random_scenario
    if isinstance(spec, str) and spec == "certified":
        return certified_random_scenario
    if isinstance(spec, (str, os.PathLike)) and Path(spec).suffix.lower() in SUFFIXES:
        return load_scenario(spec)
    if callable(spec):
        return spec
    raise ScenarioError(
        f"scenario = {spec!r} is not one of: 'paper', 'random', 'certified', a path ending in "
        ".toml or .json, a Scenario, or a callable rng -> Scenario"
    )
