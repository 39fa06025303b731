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


# The structures a cluttered layout is built round (see cluttered_scenario).
CLUTTER_STRUCTURES = ("cluster", "wall", "gapped_wall", "cluster_and_singles")


def cluttered_scenario(
    rng: np.random.Generator,
    *,
    n_obstacles: tuple[int, int] = (2, 6),
    goal_distance: tuple[float, float] = (8.0, 13.0),
    start_clearance: float = 2.5,
    goal_clearance: float = 2.0,
    radius: float = OBSTACLE_RADIUS,
    gap: tuple[float, float] = (1.0, 2.5),
    lateral: float = 4.0,
    max_tries: int = 200,
    name: str = "cluttered",
) -> Scenario:
    """Draw a cluttered layout from ``rng``: obstacles whose collision discs may overlap, as in
    the paper's own scenario. The same generator state always gives the same layout.

    Rules (start at the origin heading +x; goal bearing uniform in [0, pi/2], distance uniform
    in ``goal_distance``; count uniform in ``n_obstacles``, both ends included):

    - obstacle centres at least one obstacle *diameter* (2 ``radius``) apart, so two collision
      discs (radius 2 ``radius`` each) overlap whenever their centres are closer than two
      diameters;
    - one structure near the start->goal line (its first obstacle 30-70 % along it, within
      +-1.5 m of it), drawn uniformly from ``CLUTTER_STRUCTURES``: ``cluster`` (each obstacle
      at 1-2 diameters + 0.2 m from one already placed: a blob), ``wall`` (a row across the
      line, tilted up to +-0.6 rad, centres 1-2 diameters apart so the discs overlap: a solid
      wall to go round), ``gapped_wall`` (the same with one gap of ``gap`` m between two
      collision discs, passable when the planner's margin fits), ``cluster_and_singles`` (a
      cluster of all but one or two of the obstacles); the rest of the count as single
      obstacles anywhere within ``lateral`` m of the line, 15-90 % along it;
    - a candidate is skipped when its collision disc comes within ``start_clearance`` m of the
      start or ``goal_clearance`` m of the goal, or its centre within a diameter of another; a
      layout left with fewer than ``n_obstacles[0]`` obstacles is drawn again, at most
      ``max_tries`` times (then ``ScenarioError``).

    Certify with ``certified_cluttered_scenario``: a wall may close the way or force a detour
    longer than an episode.
    """
    lo, hi = n_obstacles
    if not all(isinstance(k, Integral) and not isinstance(k, bool) for k in (lo, hi)) or not (
        1 <= lo <= hi
    ):
        raise ScenarioError(f"n_obstacles = {n_obstacles!r} must be integers 1 <= lo <= hi")
    d_lo, d_hi = (checks.number("goal_distance", d, error=ScenarioError) for d in goal_distance)
    if not GOAL_TOLERANCE < d_lo <= d_hi:
        raise ScenarioError(
            f"goal_distance = {goal_distance!r} must satisfy {GOAL_TOLERANCE} < lo <= hi"
        )
    for label, value in (("start_clearance", start_clearance), ("goal_clearance", goal_clearance)):
        if checks.number(label, value, error=ScenarioError) < CLEARANCE_MARGIN:
            raise ScenarioError(f"{label} = {value!r} must be >= {CLEARANCE_MARGIN}")
    radius = checks.positive("radius", radius, error=ScenarioError)
    g_lo, g_hi = (checks.non_negative("gap", g, error=ScenarioError) for g in gap)
    if g_lo > g_hi:
        raise ScenarioError(f"gap = {gap!r} must satisfy lo <= hi")
    lateral = checks.non_negative("lateral", lateral, error=ScenarioError)
    max_tries = checks.count("max_tries", max_tries, error=ScenarioError)

    for _ in range(max_tries):
        distance = float(rng.uniform(d_lo, d_hi))
        bearing = float(rng.uniform(0.0, math.pi / 2))
        n = int(rng.integers(lo, hi, endpoint=True))
        layout = _Clutter(distance, bearing, radius, start_clearance, goal_clearance)
        layout.draw(rng, n, (g_lo, g_hi), lateral)
        if len(layout.centres) >= lo:
            return Scenario(
                name=name,
                start=(0.0, 0.0, 0.0),
                goal=layout.goal,
                obstacles=tuple(Obstacle(x, y, radius) for x, y in layout.centres),
            )
    raise ScenarioError(
        f"cluttered_scenario: no layout with at least {lo} obstacles in {max_tries} tries; "
        f"relax n_obstacles = {n_obstacles}, start_clearance = {start_clearance} or "
        f"goal_clearance = {goal_clearance}, or widen lateral = {lateral}"
    )


class _Clutter:
    """One cluttered layout being drawn (``cluttered_scenario``'s rules)."""

    def __init__(self, distance, bearing, radius, start_clearance, goal_clearance):
        self.distance, self.bearing = distance, bearing
        self.ax, self.ay = math.cos(bearing), math.sin(bearing)  # the line; its normal (-ay, ax)
        self.goal = (distance * self.ax, distance * self.ay)
        self.diameter, self.cd = 2.0 * radius, 4.0 * radius  # spacing floor; two collision dist.
        self.start_free = 0.5 * self.cd + start_clearance
        self.goal_free = 0.5 * self.cd + goal_clearance
        self.centres: list[tuple[float, float]] = []

    def fits(self, c: tuple[float, float]) -> bool:
        return (
            math.hypot(*c) >= self.start_free
            and math.dist(c, self.goal) >= self.goal_free
            and all(math.dist(c, o) >= self.diameter for o in self.centres)
        )

    def add(self, c: tuple[float, float]) -> None:
        if self.fits(c):
            self.centres.append(c)

    def on_line(self, t: float, off: float) -> tuple[float, float]:
        return (t * self.ax - off * self.ay, t * self.ay + off * self.ax)

    def draw(self, rng, n: int, gap: tuple[float, float], lateral: float) -> None:
        structure = CLUTTER_STRUCTURES[int(rng.integers(len(CLUTTER_STRUCTURES)))]
        first = self.on_line(rng.uniform(0.3, 0.7) * self.distance, rng.uniform(-1.5, 1.5))
        if structure in ("wall", "gapped_wall"):
            self._wall(rng, n, first, gap if structure == "gapped_wall" else None)
        else:
            size = n if structure == "cluster" else max(1, n - int(rng.integers(1, 3)))
            self._cluster(rng, size, first)
        for _ in range(_PATIENCE):  # the rest as single obstacles
            if len(self.centres) >= n:
                break
            t, off = rng.uniform(0.15, 0.9) * self.distance, rng.uniform(-lateral, lateral)
            self.add(self.on_line(t, off))

    def _wall(self, rng, n: int, first, gap) -> None:
        tilt = rng.uniform(-0.6, 0.6)  # from the normal of the line
        wx, wy = -math.sin(self.bearing + tilt), math.cos(self.bearing + tilt)
        spacing = rng.uniform(self.diameter, self.cd - 0.1)
        steps = [spacing] * (n - 1)
        if gap is not None and n > 1:  # one gap of `gap` m between two collision discs
            steps[int(rng.integers(n - 1))] = self.cd + rng.uniform(*gap)
        offsets = np.cumsum([0.0, *steps])
        for o in offsets - rng.uniform(0.0, offsets[-1]):
            self.add((first[0] + o * wx, first[1] + o * wy))

    def _cluster(self, rng, size: int, first) -> None:
        self.add(first)
        for _ in range(_PATIENCE):
            if not self.centres or len(self.centres) >= size:
                break
            base = self.centres[int(rng.integers(len(self.centres)))]
            angle = rng.uniform(0.0, 2.0 * math.pi)
            reach = rng.uniform(self.diameter, self.cd + 0.2)
            self.add((base[0] + reach * math.cos(angle), base[1] + reach * math.sin(angle)))


def discs_overlap(scenario: Scenario) -> bool:
    """Whether two of the scenario's collision discs overlap (no way between them)."""
    obstacles = scenario.obstacles
    return any(
        math.dist((a.x, a.y), (b.x, b.y)) < a.collision_distance + b.collision_distance
        for i, a in enumerate(obstacles)
        for b in obstacles[i + 1 :]
    )


def line_blocked(scenario: Scenario) -> bool:
    """Whether the straight line from the start to the goal crosses a collision disc."""
    (x0, y0), (gx, gy) = scenario.start[:2], scenario.goal
    dx, dy = gx - x0, gy - y0
    length_sq = dx * dx + dy * dy
    for ob in scenario.obstacles:
        t = min(1.0, max(0.0, ((ob.x - x0) * dx + (ob.y - y0) * dy) / length_sq))
        if math.hypot(x0 + t * dx - ob.x, y0 + t * dy - ob.y) < ob.collision_distance:
            return True
    return False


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
    return certified(
        random_scenario,
        rng,
        margin=margin,
        max_path_length=max_path_length,
        max_draws=max_draws,
        name=name,
        **random_scenario_kwargs,
    )


def certified_cluttered_scenario(
    rng: np.random.Generator,
    *,
    margin: float | None = None,
    max_path_length: float | None = None,
    max_draws: int = CERTIFY_MAX_DRAWS,
    name: str = "cluttered",
    **cluttered_scenario_kwargs,
) -> Scenario:
    """The first of successive ``cluttered_scenario(rng, ...)`` draws the planner certifies,
    with the same margin and path length as ``certified_random_scenario``."""
    return certified(
        cluttered_scenario,
        rng,
        margin=margin,
        max_path_length=max_path_length,
        max_draws=max_draws,
        name=name,
        **cluttered_scenario_kwargs,
    )


def certified(
    generator: Callable[..., Scenario],
    rng: np.random.Generator,
    *,
    margin: float | None = None,
    max_path_length: float | None = None,
    max_draws: int = CERTIFY_MAX_DRAWS,
    **generator_kwargs,
) -> Scenario:
    """The first of successive ``generator(rng, ...)`` draws that the planner certifies."""
    if isinstance(max_draws, bool) or not isinstance(max_draws, Integral) or max_draws < 1:
        raise ScenarioError(f"max_draws = {max_draws!r} must be a positive integer")
    certify = _certifier(margin, max_path_length)
    rejected: dict[str, int] = {}
    for _ in range(max_draws):
        candidate = generator(rng, **generator_kwargs)
        plan = certify(candidate)
        if plan.solvable:
            return candidate
        rejected[plan.status] = rejected.get(plan.status, 0) + 1
    counts = ", ".join(f"{k}: {v}" for k, v in sorted(rejected.items()))
    raise ScenarioError(
        f"certified {generator.__name__}: none of {max_draws} candidates certified ({counts}; "
        f"last: {plan.reason}). Relax margin, raise max_path_length or max_draws, or change the "
        f"{generator.__name__} arguments"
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
    generator: Callable[..., Scenario] | None = None,
    **generator_kwargs,
) -> CertificationStats:
    """Draw ``n`` candidates of ``generator`` (default ``random_scenario``) from ``rng`` and
    certify each, as ``certified`` would (same arguments); count the verdicts and time them."""
    generator = random_scenario if generator is None else generator
    if isinstance(n, bool) or not isinstance(n, Integral) or n < 1:
        raise ScenarioError(f"n = {n!r} must be a positive integer")
    certify = _certifier(margin, max_path_length)
    counts = {"ok": 0, "no_path": 0, "too_long": 0, "start_blocked": 0}
    seconds = cpu_seconds = 0.0
    for _ in range(n):
        candidate = generator(rng, **generator_kwargs)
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
    env's ``np_random`` each reset); ``"certified"`` -> ``certified_random_scenario`` and
    ``"cluttered"`` -> ``certified_cluttered_scenario`` (likewise); a list of these -> a
    ``Mixture`` drawing one of them uniformly per episode; a path ending in ``.toml``/``.json``
    -> ``load_scenario``; a ``Scenario`` -> itself; a callable -> itself (a custom generator).
    """
    if isinstance(spec, list | tuple) and not isinstance(spec, Scenario):
        return Mixture(tuple(spec))
    if isinstance(spec, Scenario):
        return spec
    if isinstance(spec, str) and spec == "paper":
        return paper_scenario()
    if isinstance(spec, str) and spec in GENERATORS:
        return GENERATORS[spec]
    if isinstance(spec, (str, os.PathLike)) and Path(spec).suffix.lower() in SUFFIXES:
        return load_scenario(spec)
    if callable(spec):
        return spec
    raise ScenarioError(
        f"scenario = {spec!r} is not one of: 'paper', 'random', 'certified', 'cluttered', a "
        "list of those, a path ending in .toml or .json, a Scenario, or a callable rng -> Scenario"
    )


# The layout generators a config names: each a function of the episode's np.random.Generator.
GENERATORS: dict[str, Callable[[np.random.Generator], Scenario]] = {
    "random": random_scenario,
    "certified": certified_random_scenario,
    "cluttered": certified_cluttered_scenario,
}


@dataclass(frozen=True)
class Mixture:
    """Layouts of several kinds: each episode draws the kind uniformly, then its layout, from
    the same generator (so a seed gives the same episode)."""

    kinds: tuple[str, ...]

    def __post_init__(self) -> None:
        unknown = [k for k in self.kinds if not (isinstance(k, str) and k in GENERATORS)]
        if not self.kinds or unknown:
            raise ScenarioError(
                f"scenario = {list(self.kinds)!r}: a mixture lists layout generators, at least "
                f"one, each of {sorted(GENERATORS)}"
            )

    def __call__(self, rng: np.random.Generator) -> Scenario:
        return GENERATORS[self.kinds[int(rng.integers(len(self.kinds)))]](rng)
