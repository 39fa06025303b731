"""Obstacle-field scenarios: where the vessel starts, where its goal is, what is in the way.

Geometry follows the paper (§3.3, §5): obstacles are circles of radius ``r_0 = 0.8`` m, the vessel
collides when its centre comes closer than ``2 r_0`` to an obstacle centre (eq. 28) -- the
obstacle's *collision distance* -- and reaches the goal within ``2 r_0`` of it (eq. 29). Frame:
earth-fixed x to the right, y up, heading psi in rad counter-clockwise from +x.

A scenario comes from one of five places (see ``resolve_scenario``):

- ``paper_scenario()``: the fixed canonical layout;
- ``random_scenario(rng)``: a seeded generator for a new layout per episode;
- ``certified_random_scenario(rng)``: the same, keeping only layouts ``cdrloa.world.planner``
  certifies solvable within an episode (``certification_stats`` counts what it rejects);
- ``load_scenario(path)``: a ``.toml`` or ``.json`` file (``save_scenario`` writes one)::

      name = "harbour"            # optional, defaults to the file stem
      goal_tolerance = 1.6        # optional
      start = { x = 0.0, y = 0.0, psi = 0.0 }   # psi optional, default 0
      goal = { x = 10.0, y = 8.0 }
      [[obstacles]]               # optional, any number
      x = 4.0
      y = 3.2
      radius = 0.8                # optional, default 0.8

- a ``Scenario`` built in code.

Every ``Scenario`` is validated when it is built; bad input raises ``ScenarioError`` naming the
field, the value (abbreviated when long) and, for files, the path. Files that are not data a
scenario could hold -- integers of thousands of digits, arrays nested thousands deep -- are
refused the same way, never with a bare ``OverflowError`` or ``RecursionError``.

Coordinates are bounded: every x and y (start, goal, obstacle centres) and the start heading psi
must lie within ``+-COORDINATE_LIMIT`` = 1e5 (m, rad). The vessel FMU refuses positions beyond
+-1e6 m (``VESSEL_MAX_POSITION``), so a start at 2e6 m would pass here and fail inside the FMU,
and a goal at 1e300 would make the relative observation infinite. 1e5 m leaves 9e5 m of room:
at the FMU's own speed bound of 50 m/s that is 18 000 s (36 000 control steps of 0.5 s) before an
episode could leave the FMU's range; the vessel itself makes ~1.4 m/s.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import reprlib
import time
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from numbers import Integral, Real
from pathlib import Path

import numpy as np

from ..util.atomic import write_text_atomic

OBSTACLE_RADIUS = 0.8  # r_0 (paper §5)
GOAL_TOLERANCE = 2 * OBSTACLE_RADIUS  # eq. 29
# Start and goal must lie this far outside every collision disc: a start exactly on the edge
# would collide after the first wobble, a goal on the edge could only be reached by touching it.
CLEARANCE_MARGIN = 0.1
SUFFIXES = (".toml", ".json")
# How many rejected candidates in a row make random_scenario give up on a layout and redraw it.
_PATIENCE = 100
# Bound on every x, y (m) and the start heading psi (rad); see the module docstring.
COORDINATE_LIMIT = 1.0e5


class ScenarioError(ValueError):
    """A scenario (or scenario file) is invalid; the message names the field and value."""


@dataclass(frozen=True)
class Obstacle:
    """A circle; the vessel centre must stay ``collision_distance`` away (checked by Scenario)."""

    x: float
    y: float
    radius: float = OBSTACLE_RADIUS

    @property
    def collision_distance(self) -> float:
        return 2.0 * self.radius


@dataclass(frozen=True)
class Scenario:
    """Start pose ``(x, y, psi)``, goal ``(x, y)`` and obstacles; validated on construction.

    ``obstacles`` also accepts ``(x, y)`` or ``(x, y, radius)`` sequences; numbers are stored as
    floats and containers as tuples, so a scenario is hashable and safe to share.
    """

    name: str
    start: tuple[float, float, float]
    goal: tuple[float, float]
    obstacles: tuple[Obstacle, ...] = ()
    goal_tolerance: float = GOAL_TOLERANCE

    def __post_init__(self) -> None:
        for field, value in _normalised(self).items():
            object.__setattr__(self, field, value)
        self.validate()

    def validate(self) -> Scenario:
        """Raise ``ScenarioError`` unless the scenario is usable; return it for chaining.

        Checks: finite numbers (bool and str are not numbers), radius > 0, goal_tolerance > 0,
        start and goal at least ``CLEARANCE_MARGIN`` outside every collision disc, and the goal
        farther than ``goal_tolerance`` from the start (else the episode would end at once).
        """
        _normalised(self)  # type, finiteness and sign checks
        for label, point in (("start", self.start[:2]), ("goal", self.goal)):
            for i, ob in enumerate(self.obstacles):
                distance = math.dist(point, (ob.x, ob.y))
                need = ob.collision_distance + CLEARANCE_MARGIN
                if distance < need:
                    where = "lies inside" if distance < ob.collision_distance else "is too close to"
                    raise ScenarioError(
                        f"{label} {_pt(point)} {where} obstacles[{i}] (centre {_pt((ob.x, ob.y))}, "
                        f"collision distance {_num(ob.collision_distance)}): distance "
                        f"{_num(distance)} m, need at least {_num(need)} m "
                        f"(collision distance + {CLEARANCE_MARGIN} m margin)"
                    )
        gap = math.dist(self.start[:2], self.goal)
        if gap <= self.goal_tolerance:
            raise ScenarioError(
                f"goal {_pt(self.goal)} is within goal_tolerance = {_num(self.goal_tolerance)} "
                f"of start {_pt(self.start[:2])} (distance {_num(gap)}): the episode would end "
                "at once"
            )
        return self

    @cached_property
    def _obstacle_array(self) -> np.ndarray:
        array = np.array([(o.x, o.y, o.radius) for o in self.obstacles], dtype=float)
        array = array.reshape(len(self.obstacles), 3)
        array.flags.writeable = False  # shared by every caller, so nobody may edit it
        return array

    def obstacle_array(self) -> np.ndarray:
        """Obstacles as a read-only ``(N, 3)`` float array of ``x, y, radius`` (built once)."""
        return self._obstacle_array

    def mirrored(self) -> Scenario:
        """This scenario reflected in the start's centre line (through the start, along its
        heading): what lay to port lies to starboard, the start stays. A port-starboard
        symmetric vessel lives through the mirror image of each of its episodes here, so a
        policy's success on both says whether it favours one side (``mirrored:`` in
        ``cdrloa validate --scenarios``)."""
        x0, y0, psi = self.start
        c, s = math.cos(2.0 * psi), math.sin(2.0 * psi)

        def reflect(x: float, y: float) -> tuple[float, float]:
            dx, dy = x - x0, y - y0
            return x0 + c * dx + s * dy, y0 + s * dx - c * dy

        return dataclasses.replace(
            self, name=f"{self.name}-mirrored", goal=reflect(*self.goal),
            obstacles=tuple((*reflect(o.x, o.y), o.radius) for o in self.obstacles),
        )  # fmt: skip

    def to_dict(self) -> dict:
        """The file schema as plain dicts, lists and floats (JSON- and TOML-serialisable)."""
        x, y, psi = self.start
        return {
            "name": self.name,
            "goal_tolerance": self.goal_tolerance,
            "start": {"x": x, "y": y, "psi": psi},
            "goal": {"x": self.goal[0], "y": self.goal[1]},
            "obstacles": [{"x": o.x, "y": o.y, "radius": o.radius} for o in self.obstacles],
        }

    @classmethod
    def from_dict(cls, data: object, *, default_name: str = "scenario") -> Scenario:
        """Build from the file schema; unknown, missing or mistyped keys raise ``ScenarioError``."""
        top = _table(data, "top level", _TOP_KEYS, required=("start", "goal"))
        start = _table(top["start"], "start", ("x", "y", "psi"), required=("x", "y"))
        goal = _table(top["goal"], "goal", ("x", "y"), required=("x", "y"))
        entries = top.get("obstacles", [])
        if not isinstance(entries, list):
            raise ScenarioError(
                f"obstacles = {_short(entries)} must be an array of tables ([[obstacles]] in "
                "TOML, a list of objects in JSON)"
            )
        obstacles = []
        for i, entry in enumerate(entries):
            ob = _table(entry, f"obstacles[{i}]", ("x", "y", "radius"), required=("x", "y"))
            obstacles.append(Obstacle(ob["x"], ob["y"], ob.get("radius", OBSTACLE_RADIUS)))
        return cls(
            name=top.get("name", default_name),
            start=(start["x"], start["y"], start.get("psi", 0.0)),
            goal=(goal["x"], goal["y"]),
            obstacles=tuple(obstacles),
            goal_tolerance=top.get("goal_tolerance", GOAL_TOLERANCE),
        )


_TOP_KEYS = ("name", "goal_tolerance", "start", "goal", "obstacles")


def _normalised(s: Scenario) -> dict:
    """Checked, float/tuple-converted field values of ``s`` (raises ``ScenarioError``)."""
    if not isinstance(s.name, str) or not s.name:
        raise ScenarioError(f"name = {_short(s.name)} must be a non-empty string")
    start = _point(s.start, "start", ("x", "y", "psi"))
    goal = _point(s.goal, "goal", ("x", "y"))
    if isinstance(s.obstacles, (str, bytes)) or not isinstance(s.obstacles, Sequence):
        raise ScenarioError(f"obstacles = {_short(s.obstacles)} must be a sequence of Obstacle")
    obstacles = []
    for i, ob in enumerate(s.obstacles):
        if not isinstance(ob, Obstacle):
            if (
                isinstance(ob, (str, bytes))
                or not isinstance(ob, Sequence)
                or len(ob) not in (2, 3)
            ):
                raise ScenarioError(
                    f"obstacles[{i}] = {_short(ob)} must be an Obstacle or (x, y[, radius])"
                )
            ob = Obstacle(*ob)
        where = f"obstacles[{i}]"
        radius = _real(ob.radius, f"{where}.radius")
        if radius <= 0:
            raise ScenarioError(f"{where}.radius = {_short(ob.radius)} must be positive")
        x = _real(ob.x, f"{where}.x", COORDINATE_LIMIT, "m")
        obstacles.append(Obstacle(x, _real(ob.y, f"{where}.y", COORDINATE_LIMIT, "m"), radius))
    tolerance = _real(s.goal_tolerance, "goal_tolerance")
    if tolerance <= 0:
        raise ScenarioError(f"goal_tolerance = {_short(s.goal_tolerance)} must be positive")
    return {
        "start": start,
        "goal": goal,
        "obstacles": tuple(obstacles),
        "goal_tolerance": tolerance,
    }


def _real(value: object, where: str, limit: float | None = None, unit: str = "") -> float:
    """``value`` as a finite float (within ``+-limit`` if given), else ``ScenarioError``."""
    # bool is an int subclass, but `x = true` in a file is a typo, not 1.0
    if isinstance(value, bool) or not isinstance(value, Real):
        raise ScenarioError(
            f"{where} = {_short(value)} must be a number (got {type(value).__name__})"
        )
    try:
        number = float(value)
    except OverflowError:  # an int beyond the float range: finite, but out of any bound
        if limit is None:
            raise ScenarioError(f"{where} = {_short(value)} must be finite") from None
        number = math.inf if value > 0 else -math.inf
    else:
        if not math.isfinite(number):
            raise ScenarioError(f"{where} = {_short(value)} must be finite")
    if limit is not None and not -limit <= number <= limit:
        raise ScenarioError(
            f"{where} = {_short(value)} is outside +-{limit:g} {unit} (COORDINATE_LIMIT: the "
            f"vessel FMU accepts positions within +-{_FMU_POSITION_LIMIT:g} m, and the bound "
            "leaves room for the whole episode)"
        )
    return number


_FMU_POSITION_LIMIT = 1.0e6  # VESSEL_MAX_POSITION in fmu_build/vessel/vessel.h
_POINT_UNITS = {"x": "m", "y": "m", "psi": "rad"}


def _point(value: object, where: str, names: tuple[str, ...]) -> tuple[float, ...]:
    if (
        isinstance(value, (str, bytes))
        or not isinstance(value, Sequence)
        or len(value) != len(names)
    ):
        raise ScenarioError(f"{where} = {_short(value)} must be ({', '.join(names)})")
    return tuple(
        _real(v, f"{where}.{n}", COORDINATE_LIMIT, _POINT_UNITS[n])
        for v, n in zip(value, names, strict=True)
    )


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxstring, _REPR.maxother, _REPR.maxlong = 3, 60, 60, 40
_REPR.maxlist = _REPR.maxtuple = _REPR.maxdict = 8


def _short(value: object) -> str:
    """``repr(value)``, abbreviated: a file may hold a 1 MB string or a 400-digit number."""
    if isinstance(value, int) and value.bit_length() > 10_000:  # repr() itself would refuse it
        return f"<an integer of about {int(value.bit_length() * math.log10(2)) + 1} digits>"
    try:
        return _REPR.repr(value)
    except (ValueError, RecursionError):
        return f"<a {type(value).__name__}>"


def _table(value: object, where: str, allowed: tuple[str, ...], *, required) -> Mapping:
    if not isinstance(value, Mapping):
        raise ScenarioError(
            f"{where} = {_short(value)} must be a table/object with keys {', '.join(allowed)}"
        )
    unknown = [k for k in value if k not in allowed]
    if unknown:
        raise ScenarioError(
            f"unknown key {_short(unknown[0])} in {where} (allowed: {', '.join(allowed)})"
        )
    missing = [k for k in required if k not in value]
    if missing:
        raise ScenarioError(f"missing required key {missing[0]!r} in {where}")
    return value


def _num(v: float) -> str:
    return repr(round(float(v), 6))


def _pt(p) -> str:
    return "(" + ", ".join(_num(v) for v in p) + ")"


def paper_scenario() -> Scenario:
    """The canonical layout: start ``(0, 0)`` heading +x (psi = 0), goal top right at ``(10, 8)``.

    The goal is 12.8 m away, so the vessel (~1-1.4 m/s, 50 steps of 0.5 s = 25 s) has room for a
    detour of about twice that. Three obstacles of radius 0.8 (collision distance 1.6):

    ===  ============  =====================================================================
    A    (4.0, 3.2)    on the start->goal line at 40 %; 5.1 m from the start (3.5 m clear)
    B    (6.4, 5.12)   on the line at 64 %; 4.6 m from the goal (3.0 m clear)
    C    (4.0, 6.0)    2.2 m left of the line, beside A and B
    ===  ============  =====================================================================

    A and B sit exactly on the straight line and their collision discs overlap (centres 3.07 m
    apart < 3.2 m), so the line is blocked from 28 % to 77 % of its length with no slit between
    them. C overlaps both A and B and closes the left (upper) side, so the short way round is to
    the right (below), which is also where the vessel already points at psi = 0. That corridor
    is wide open: the polyline ``(0, 0) -> (5, -1.5) -> (11.5, 3) -> (10, 8)`` (18.4 m) stays more
    than 2.6 m clear of every collision disc, room for the ~1 m turning circle and the weave of
    a bang-bang rudder. Going round the left of C is possible but longer.
    """
    return Scenario(
        name="paper",
        start=(0.0, 0.0, 0.0),
        goal=(10.0, 8.0),
        obstacles=(Obstacle(4.0, 3.2), Obstacle(6.4, 5.12), Obstacle(4.0, 6.0)),
    )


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
    d_lo, d_hi = (_real(d, "goal_distance") for d in goal_distance)
    if not GOAL_TOLERANCE < d_lo <= d_hi:
        raise ScenarioError(
            f"goal_distance = {goal_distance!r} must satisfy {GOAL_TOLERANCE} < lo <= hi"
        )
    a_lo, a_hi = (_real(a, "along") for a in along)
    if not 0.0 <= a_lo <= a_hi <= 1.0:
        raise ScenarioError(f"along = {along!r} must satisfy 0 <= lo <= hi <= 1")
    for label, value in (("start_clearance", start_clearance), ("goal_clearance", goal_clearance)):
        if _real(value, label) < CLEARANCE_MARGIN:
            raise ScenarioError(f"{label} = {value!r} must be >= {CLEARANCE_MARGIN}")
    if _real(radius, "radius") <= 0:
        raise ScenarioError(f"radius = {radius!r} must be positive")
    if _real(lateral, "lateral") < 0:
        raise ScenarioError(f"lateral = {lateral!r} must be >= 0")
    _real(min_gap, "min_gap")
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
    from . import planner  # the planner builds on Scenario, so it is imported late

    margin, max_path_length = planner.check_limits(
        planner.DEFAULT_MARGIN if margin is None else margin,
        planner.DEFAULT_MAX_PATH_LENGTH if max_path_length is None else max_path_length,
    )

    def certify(scenario: Scenario):
        return planner.plan_path(scenario, margin=margin, max_path_length=max_path_length)

    return certify


def load_scenario(path: str | os.PathLike) -> Scenario:
    """Read a ``.toml`` or ``.json`` scenario file (schema in the module docstring)."""
    path = Path(path)
    suffix = _suffix(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{path}: cannot read scenario file: {exc}") from exc
    kind = suffix[1:].upper()
    try:
        if suffix == ".toml":
            data = tomllib.loads(text)
        else:
            data = json.loads(text, object_pairs_hook=_no_duplicates)
    except RecursionError:
        raise ScenarioError(
            f"{path}: malformed {kind}: arrays/tables nested too deeply (a scenario needs 3 levels)"
        ) from None
    # ValueError also covers the decode errors and integers of more than 4300 digits
    except ValueError as exc:
        raise ScenarioError(f"{path}: malformed {kind}: {exc}") from exc
    try:
        return Scenario.from_dict(data, default_name=path.stem)
    except ScenarioError as exc:
        raise ScenarioError(f"{path}: {exc}") from exc


def save_scenario(scenario: Scenario, path: str | os.PathLike) -> Path:
    """Write ``scenario`` as TOML or JSON (by suffix), atomically; return the path."""
    path = Path(path)
    data = scenario.to_dict()
    text = _to_toml(data) if _suffix(path) == ".toml" else json.dumps(data, indent=2) + "\n"
    return write_text_atomic(path, text)


def perturbed_start(
    scenario: Scenario, rng: np.random.Generator, position: float, heading: float, name: str
) -> Scenario:
    """``scenario`` from a start moved uniformly within +-``position`` m in x and y and
    +-``heading`` rad in psi (three draws from ``rng``)."""
    dx, dy, dpsi = rng.uniform(-1, 1, 3)
    x, y, psi = scenario.start
    start = (x + position * dx, y + position * dy, psi + heading * dpsi)
    return dataclasses.replace(scenario, name=name, start=start)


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


def _suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise ScenarioError(
            f"{path}: unsupported scenario file suffix {path.suffix!r} (expected .toml or .json)"
        )
    return suffix


def _no_duplicates(pairs: list[tuple[str, object]]) -> dict:
    # json keeps the last of duplicate keys silently; TOML rejects them, so JSON should too
    data = {}
    for key, value in pairs:
        if key in data:
            raise ScenarioError(f"duplicate key {key!r}")
        data[key] = value
    return data


def _to_toml(data: dict) -> str:
    """The schema's TOML: scalars, two inline tables, then one ``[[obstacles]]`` per obstacle."""

    def inline(table: dict) -> str:
        return "{ " + ", ".join(f"{k} = {_toml_value(v)}" for k, v in table.items()) + " }"

    lines = [
        f"name = {_toml_value(data['name'])}",
        f"goal_tolerance = {_toml_value(data['goal_tolerance'])}",
        f"start = {inline(data['start'])}",
        f"goal = {inline(data['goal'])}",
    ]
    for ob in data["obstacles"]:
        lines += ["", "[[obstacles]]"] + [f"{k} = {_toml_value(v)}" for k, v in ob.items()]
    return "\n".join(lines) + "\n"


def _toml_value(value: object) -> str:
    if isinstance(value, float):
        return repr(value)  # shortest round-trip form; validation already ruled out nan/inf
    # basic string: escape quote and backslash, and every control character TOML forbids raw
    out = []
    for ch in str(value):
        if ch in '"\\':
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'
