"""Obstacle-field scenarios: where the vessel starts, where its goal is, what is in the way.

Geometry follows the paper (§3.3, §5): obstacles are circles of radius ``r_0 = 0.8`` m, the vessel
collides when its centre comes closer than ``2 r_0`` to an obstacle centre (eq. 28) -- the
obstacle's *collision distance* -- and reaches the goal within ``2 r_0`` of it (eq. 29). Frame:
earth-fixed x to the right, y up, heading psi in rad counter-clockwise from +x.

A scenario comes from one of five places (see ``cdrloa.world.layouts.resolve_scenario``):

- ``paper_scenario()``: the fixed canonical layout;
- ``random_scenario(rng)`` (``cdrloa.world.layouts``): a seeded generator for a new layout per
  episode;
- ``certified_random_scenario(rng)`` (there too): the same, keeping only layouts
  ``cdrloa.world.planner`` certifies solvable within an episode (``certification_stats`` counts
  what it rejects);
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
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from numbers import Real
from pathlib import Path

import numpy as np
import tomli_w

from ..util.atomic import write_text_atomic

OBSTACLE_RADIUS = 0.8  # r_0 (paper §5)
GOAL_TOLERANCE = 2 * OBSTACLE_RADIUS  # eq. 29
# Start and goal must lie this far outside every collision disc: a start exactly on the edge
# would collide after the first wobble, a goal on the edge could only be reached by touching it.
CLEARANCE_MARGIN = 0.1
SUFFIXES = (".toml", ".json")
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
            self,
            name=f"{self.name}-mirrored",
            goal=reflect(*self.goal),
            obstacles=tuple((*reflect(o.x, o.y), o.radius) for o in self.obstacles),
        )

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
    text = tomli_w.dumps(data) if _suffix(path) == ".toml" else json.dumps(data, indent=2) + "\n"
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
