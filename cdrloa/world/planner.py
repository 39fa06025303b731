"""Shortest collision-free path from the start to the goal disc: the certificate that a scenario
is solvable within an episode.

The vessel's centre collides within ``collision_distance`` (2 r_0) of an obstacle centre, so the
planner works in the vessel centre's free space with each obstacle inflated to a circle of
radius ``collision_distance + margin``. Among circles the shortest path is exact on the
*tangent graph*: straight pieces along tangents (start to circle, circle to circle, circle to
goal) joined by arcs of the circles, searched with Dijkstra. No grid, so no resolution error and
no cost that grows with the map: for the generator's 2-5 obstacles a plan takes well under a
millisecond.

The target is the goal *disc* (the vessel reaches the goal within ``goal_tolerance``): a path
ends where it first touches the disc. The shortest path to a disc ends on a straight piece
aimed at the goal centre (from the start, or from where a line through the goal centre touches
an inflated circle) or, when inflated circles overlap the disc, where the rim meets one of
them; these are the graph's ways in. A straight run to such a meeting point is not an edge:
the path gets there along the circle instead, so its length can come out a little long.

The certificate errs only on the safe side: every piece of a returned path is checked against
every inflated circle, so no path is reported that does not exist (its waypoints, arcs drawn as
chords, keep the margin to within 3 mm), and a missed shortcut can only make it longer.

``margin`` (``DEFAULT_MARGIN`` = 0.5 m) is the clearance the plan keeps beyond the collision
disc, so it closes every gap narrower than ``2 * margin`` = 1.0 m between collision discs --
which is the point: ``random_scenario`` allows 0.5 m channels. The vessel cannot steer straight
(every action has the rudder hard over, so it weaves, and it slips sideways in turns): on the
tuning stream the privileged ``cdrloa.control.tracker.PathTrackerController`` strays from its
plan by 0.25 m in the median and 0.8 m at the 95th percentile (calm; 0.20 and 0.67 m disturbed). How
narrow a gap it threads was measured head-on through a fence of discs with one gap
(``research/planner_ceiling.py``, 60 runs per width, calm / disturbed): 0.6 m gaps (what
margin 0.3 would certify) in 70 / 70 % of runs, 1.0 m gaps (margin 0.5) in 87 / 90 %, 1.2 m
gaps (margin 0.6) in 97 / 98 %. So 0.5 m certifies only gaps the best controller here gets
through about nine times in ten. A wider margin costs detours: at 0.8 m, 1.5 % of the default
generator's layouts are too long for an episode, none at 0.5 m (or 0.3 m).

``max_path_length`` (``DEFAULT_MAX_PATH_LENGTH`` = 18 m) is the horizon check: the plan must fit
the episode (50 steps of 0.5 s = 25 s, from rest). Measured with the real FMU through the env
(``research/planner_ceiling.py``): driven by ``PathTrackerController`` at its 20 N cruise
thrust along 200 routes too long to finish (tuning stream, goals 26-32 m away), the vessel gets
27.5 m along its plan in 25 s in the median and 25.3 m at the 5th percentile, calm; 26.3 and
24.4 m with the disturbance (gain 1: a mean -3 N surge force). 18 m is 3/4 of the disturbed
5th percentile: the remaining quarter pays for the slower approach to the goal, the detour of
a wider berth than the certified one, and a bad start.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np

from ..util import checks
from .scenario import Scenario, ScenarioError

DEFAULT_MARGIN = 0.5  # m beyond the collision disc; see the module docstring
DEFAULT_MAX_PATH_LENGTH = 18.0  # m; see the module docstring
# Arcs become polyline waypoints at most this many radians apart: the chord then cuts at most
# r (1 - cos 0.05) < 3 mm into a 2 m circle, well inside the margin.
ARC_STEP = 0.1
_EPS = 1e-9  # geometric tolerance: a tangent touches its circle, it does not cut it

# Plan.status values
OK, NO_PATH, TOO_LONG, START_BLOCKED = "ok", "no_path", "too_long", "start_blocked"


@dataclass(frozen=True, eq=False)
class Plan:
    """A planned path, or why there is none.

    ``waypoints``: read-only (N, 2) polyline from the start to the first point on the goal
    disc's rim, arcs sampled every ``ARC_STEP`` rad; (0, 2) when no path exists.
    ``length``: the polyline's length (inf without a path). ``solvable``: a path exists and fits
    ``max_path_length``. ``status``: ``OK``, ``NO_PATH``, ``START_BLOCKED`` or ``TOO_LONG`` (a
    path exists but is longer; it is kept). ``reason``: a sentence when not solvable, else "".
    """

    waypoints: np.ndarray
    length: float
    solvable: bool
    status: str
    reason: str = ""
    margin: float = DEFAULT_MARGIN  # the margin it was planned with


def plan_path(
    scenario: Scenario,
    *,
    margin: float = DEFAULT_MARGIN,
    max_path_length: float = DEFAULT_MAX_PATH_LENGTH,
) -> Plan:
    """The shortest path for the vessel centre from ``scenario.start`` to its goal disc that
    keeps ``margin`` m outside every collision disc, checked against ``max_path_length`` (m;
    ``math.inf`` skips the horizon check)."""
    if not isinstance(scenario, Scenario):
        raise ScenarioError(f"scenario = {scenario!r} must be a Scenario")
    margin, max_path_length = check_limits(margin, max_path_length)
    circles = [(o.x, o.y, o.collision_distance + margin) for o in scenario.obstacles]
    start = scenario.start[:2]
    for i, (cx, cy, rho) in enumerate(circles):
        distance = math.hypot(start[0] - cx, start[1] - cy)
        if distance < rho - _EPS:
            return _no_plan(
                START_BLOCKED,
                f"start {_pt(start)} is {distance:.3f} m from obstacles[{i}], within its "
                f"collision distance + margin = {rho:.3f} m",
                margin,
            )
    pieces = _TangentGraph(circles, start, scenario.goal, scenario.goal_tolerance).shortest()
    if pieces is None:
        return _no_plan(
            NO_PATH,
            f"no path keeps {margin} m outside the collision discs from start {_pt(start)} to "
            f"the goal disc at {_pt(scenario.goal)}: inflated obstacles close it off",
            margin,
        )
    waypoints = _truncate_at_disc(_polyline(pieces), scenario.goal, scenario.goal_tolerance)
    waypoints.flags.writeable = False
    length = float(np.sum(np.hypot(*np.diff(waypoints, axis=0).T)))
    if length > max_path_length:
        return Plan(
            waypoints,
            length,
            False,
            TOO_LONG,
            f"the shortest path is {length:.2f} m, longer than max_path_length = "
            f"{max_path_length:g} m (what the vessel covers in an episode)",
            margin,
        )
    return Plan(waypoints, length, True, OK, "", margin)


def check_limits(margin: object, max_path_length: object) -> tuple[float, float]:
    """``(margin, max_path_length)`` as floats, or ``ScenarioError`` naming the bad one."""
    return (
        checks.non_negative("margin", margin, error=ScenarioError),
        checks.positive("max_path_length", max_path_length, allow_inf=True, error=ScenarioError),
    )


def _no_plan(status: str, reason: str, margin: float) -> Plan:
    empty = np.empty((0, 2))
    empty.flags.writeable = False
    return Plan(empty, math.inf, False, status, reason, margin)


class _TangentGraph:
    """Nodes: the start, tangent points on the inflated circles, and the goal (a virtual node
    reached from points whose straight approach to the disc is free). Edges: free tangent
    segments, free arcs between neighbouring points on a circle, and the approaches."""

    def __init__(self, circles, start, goal, tolerance):
        self.circles = circles
        self.goal, self.tolerance = goal, tolerance
        self.points: list[tuple[float, float]] = [tuple(start)]  # node 0 is the start
        self.on_circle: list[list[tuple[float, int]]] = [[] for _ in circles]  # (angle, node)
        self.edges: list[list[tuple[float, int, tuple]]] = [[]]  # node -> (cost, node, piece)
        self.goal_edges: dict[int, float] = {}  # node -> cost of its approach to the disc
        self._build()

    # --- construction ---------------------------------------------------------------------

    def _node(self, p, circle: int | None = None) -> int | None:
        """A new node at ``p`` (on ``circle``), or None when p lies inside another circle."""
        for k, (cx, cy, rho) in enumerate(self.circles):
            if k != circle and math.hypot(p[0] - cx, p[1] - cy) < rho - _EPS:
                return None
        self.points.append(p)
        self.edges.append([])
        node = len(self.points) - 1
        if circle is not None:
            cx, cy, _ = self.circles[circle]
            self.on_circle[circle].append((math.atan2(p[1] - cy, p[0] - cx), node))
        return node

    def _segment(self, a: int, b: int) -> None:
        pa, pb = self.points[a], self.points[b]
        if self._free(pa, pb):
            cost = math.dist(pa, pb)
            self.edges[a].append((cost, b, ("line", pa, pb)))
            self.edges[b].append((cost, a, ("line", pb, pa)))

    def _free(self, a, b) -> bool:
        return all(_segment_distance(c, a, b) >= c[2] - _EPS for c in self.circles)

    def _build(self) -> None:
        circles, goal = self.circles, self.goal
        start = 0
        direct = self._approach(self.points[start])
        if direct is not None:  # the straight run is free: nothing is shorter
            self.goal_edges[start] = direct
            return
        # start -> circle tangents
        for i, c in enumerate(circles):
            for t in _point_tangents(self.points[start], c):
                node = self._node(t, i)
                if node is not None:
                    self._segment(start, node)
        # circle -> circle tangents (outer and inner)
        for i in range(len(circles)):
            for j in range(i + 1, len(circles)):
                for p, q in _bitangents(circles[i], circles[j]):
                    a = self._node(p, i)
                    b = self._node(q, j) if a is not None else None
                    if b is not None:
                        self._segment(a, b)
        # circle -> goal disc: along a line through the goal centre, or where the rim meets
        for i, c in enumerate(circles):
            for t in _point_tangents(goal, c):
                node = self._node(t, i)
                if node is not None:
                    cost = self._approach(t)
                    if cost is not None:
                        self.goal_edges[node] = cost
            for p in _circle_intersections(c, (*goal, self.tolerance)):
                node = self._node(p, i)
                if node is not None:
                    self.goal_edges[node] = 0.0
        self._arcs()

    def _approach(self, p) -> float | None:
        """Cost of the straight run from ``p`` to the nearest point of the goal disc, if free."""
        gx, gy = self.goal
        d = math.hypot(p[0] - gx, p[1] - gy)
        if d <= self.tolerance:
            return 0.0
        s = self.tolerance / d
        rim = (gx + (p[0] - gx) * s, gy + (p[1] - gy) * s)
        return d - self.tolerance if self._free(p, rim) else None

    def _arcs(self) -> None:
        """Joins neighbouring nodes on each circle by the arc between them, unless another
        circle covers part of it."""
        for i, nodes in enumerate(self.on_circle):
            if len(nodes) < 2:
                continue
            cx, cy, rho = self.circles[i]
            blockers = []  # centre angle of the part of circle i inside each overlapping circle
            for k, (kx, ky, krho) in enumerate(self.circles):
                d = math.hypot(kx - cx, ky - cy)
                if k != i and abs(rho - krho) < d < rho + krho:
                    blockers.append(math.atan2(ky - cy, kx - cx))
            nodes.sort()
            for (a0, n0), (a1, n1) in zip(nodes, nodes[1:] + nodes[:1], strict=True):
                sweep = (a1 - a0) % (2 * math.pi)  # counter-clockwise from n0 to n1
                if any((b - a0) % (2 * math.pi) < sweep for b in blockers):
                    continue
                piece = ("arc", (cx, cy, rho), a0, sweep)
                back = ("arc", (cx, cy, rho), a1, -sweep)
                self.edges[n0].append((rho * sweep, n1, piece))
                self.edges[n1].append((rho * sweep, n0, back))

    # --- search ---------------------------------------------------------------------------

    def shortest(self) -> list[tuple] | None:
        """The pieces of the shortest path to the goal disc (Dijkstra), or None."""
        best = [math.inf] * len(self.points)
        came: list[tuple[int, tuple] | None] = [None] * len(self.points)
        best[0] = 0.0
        heap = [(0.0, 0)]
        finish, finish_cost = None, math.inf
        while heap:
            cost, node = heapq.heappop(heap)
            if cost > best[node]:
                continue
            if cost >= finish_cost:
                break
            if node in self.goal_edges and cost + self.goal_edges[node] < finish_cost:
                finish, finish_cost = node, cost + self.goal_edges[node]
            for step, other, piece in self.edges[node]:
                if cost + step < best[other]:
                    best[other] = cost + step
                    came[other] = (node, piece)
                    heapq.heappush(heap, (cost + step, other))
        if finish is None:
            return None
        pieces = [("approach", self.points[finish])]
        node = finish
        while came[node] is not None:
            node, piece = came[node]
            pieces.append(piece)
        pieces.append(("start", self.points[0]))
        return pieces[::-1]


def _polyline(pieces: list[tuple]) -> np.ndarray:
    """Waypoints of the path; the final approach runs toward the goal centre (truncated later)."""
    points = [pieces[0][1]]
    for piece in pieces[1:]:
        kind = piece[0]
        if kind == "line":
            points.append(piece[2])
        elif kind == "arc":
            (cx, cy, rho), a0, sweep = piece[1:]
            n = max(1, math.ceil(abs(sweep) / ARC_STEP))
            points += [
                (cx + rho * math.cos(a0 + sweep * k / n), cy + rho * math.sin(a0 + sweep * k / n))
                for k in range(1, n + 1)
            ]
    return np.array(points, dtype=float)


def _truncate_at_disc(points: np.ndarray, goal, tolerance: float) -> np.ndarray:
    """The polyline up to where it first touches the goal disc; the last point (the approach's
    start) is first extended toward the goal centre to meet the rim."""
    g = np.asarray(goal, dtype=float)
    last = points[-1]
    d = math.dist(last, g)
    if d > tolerance:
        points = np.vstack([points, g + (last - g) * (tolerance / d)])
    for k in range(len(points) - 1):
        a, b = points[k], points[k + 1]
        if _segment_distance(g, a, b) <= tolerance + _EPS:
            return np.vstack([points[: k + 1], _rim_crossing(a, b, g, tolerance)])
    return points


def _rim_crossing(a, b, g, tolerance: float) -> np.ndarray:
    """The first point of segment a -> b (a outside the disc, the segment touching it) on the
    disc's rim."""
    d, f = b - a, a - g
    qa, qb, qc = d @ d, 2 * (f @ d), f @ f - tolerance * tolerance
    t = (-qb - math.sqrt(max(qb * qb - 4 * qa * qc, 0.0))) / (2 * qa)
    return a + min(max(t, 0.0), 1.0) * d


# --- circle geometry ----------------------------------------------------------------------------


def _segment_distance(c, a, b) -> float:
    """Distance from the centre of circle ``c`` to the segment a-b."""
    ax, ay = a
    dx, dy = b[0] - ax, b[1] - ay
    fx, fy = c[0] - ax, c[1] - ay
    length_sq = dx * dx + dy * dy
    t = 0.0 if length_sq == 0.0 else min(max((fx * dx + fy * dy) / length_sq, 0.0), 1.0)
    return math.hypot(fx - t * dx, fy - t * dy)


def _point_tangents(p, c) -> list[tuple[float, float]]:
    """Where the two tangents from point ``p`` touch circle ``c`` (none when p is inside)."""
    cx, cy, rho = c
    dx, dy = p[0] - cx, p[1] - cy
    d = math.hypot(dx, dy)
    if d <= rho:
        return []
    base, spread = math.atan2(dy, dx), math.acos(rho / d)
    return [
        (cx + rho * math.cos(base + s), cy + rho * math.sin(base + s)) for s in (spread, -spread)
    ]


def _bitangents(c1, c2) -> list[tuple[tuple[float, float], tuple[float, float]]]:
    """Touching points (on c1, on c2) of the common tangents: the two outer ones when neither
    circle contains the other, the two inner (crossing) ones when they are disjoint."""
    x1, y1, r1 = c1
    x2, y2, r2 = c2
    d = math.hypot(x2 - x1, y2 - y1)
    base = math.atan2(y2 - y1, x2 - x1)
    out = []
    for sign in (1.0, -1.0):  # outer: both circles on one side; inner: on opposite sides
        cos_angle = (r1 - sign * r2) / d if d > 0 else 2.0
        if abs(cos_angle) >= 1.0:
            continue
        angle = math.acos(cos_angle)
        for turn in (angle, -angle):  # the normal of the tangent line, from c1
            nx, ny = math.cos(base + turn), math.sin(base + turn)
            out.append(((x1 + r1 * nx, y1 + r1 * ny), (x2 + sign * r2 * nx, y2 + sign * r2 * ny)))
    return out


def _circle_intersections(c1, c2) -> list[tuple[float, float]]:
    """The points where the rims of two circles cross (none when they do not)."""
    x1, y1, r1 = c1
    x2, y2, r2 = c2
    d = math.hypot(x2 - x1, y2 - y1)
    if not abs(r1 - r2) < d < r1 + r2:
        return []
    along = (r1 * r1 - r2 * r2 + d * d) / (2 * d)
    half = math.sqrt(max(r1 * r1 - along * along, 0.0))
    ux, uy = (x2 - x1) / d, (y2 - y1) / d
    mx, my = x1 + along * ux, y1 + along * uy
    return [(mx - half * uy, my + half * ux), (mx + half * uy, my - half * ux)]


def _pt(p) -> str:
    return "(" + ", ".join(f"{float(v):.3f}" for v in p) + ")"
