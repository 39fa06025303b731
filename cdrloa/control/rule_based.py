"""Classical controllers over the same four actions: the floors a learned policy must beat.

- ``RuleBasedController``: steers the rudder toward the goal bearing, holds the thrust around a
  cruise level and reacts to the sonar: in paper mode (binary sigma only) it aims
  ``avoid_angle`` to starboard of the goal while an obstacle is detected; in relative mode it
  turns away from the side whose beams read closer.
- ``ModelPredictiveController``: relative mode only; plans over short action sequences with the
  vessel model against the obstacles its sonar echoes imply (see its docstring).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from ..env.observation import ACTIONS
from ..env.vessel_avoid import VesselAvoidEnv
from ..plant.model import VesselModel
from ..util import checks
from ..world.geometry import wrap_angle
from ..world.scenario import GOAL_TOLERANCE, OBSTACLE_RADIUS


class RuleBasedController:
    def __init__(
        self,
        env,
        cruise_thrust: float = 15.0,
        avoid_angle: float = -math.pi / 3,
        react_range: float = 3.0,
    ):
        self.env: VesselAvoidEnv = env.unwrapped
        self.cruise_thrust = cruise_thrust
        self.avoid_angle = avoid_angle  # heading offset from the goal while sigma = 1 (paper mode)
        react_range = checks.positive("react_range", react_range)  # m
        # relative mode: an echo ahead nearer than react_range [m] (the paper's r_d) is one to
        # turn from; a longer sonar does not make the rule turn from farther away (at 5 m it
        # turned from whatever it saw ahead and timed out in ~90 % of the layouts)
        self._react = min(1.0, react_range / self.env.sonar_range)  # in normalised range
        features = self.env.features
        self._index = {name: i for i, name in enumerate(features)}
        beams = [i for i, name in enumerate(features) if name.startswith("sonar_")]
        self._beams = np.array(beams, dtype=int)
        angles = self._beam_angles = self.env.beam_angles
        self._ahead = np.abs(angles) < math.pi / 2
        # the beams compared when turning: each side's beams ahead of abeam; a side that has
        # none (4 beams: astern, starboard, ahead, port) uses its abeam beam instead, so the
        # ring still tells which side is closer (more beams: unchanged)
        self._left = self._ahead & (angles > 0)
        self._right = self._ahead & (angles < 0)
        if not self._left.any():
            self._left = np.isclose(angles, math.pi / 2)
        if not self._right.any():
            self._right = np.isclose(angles, -math.pi / 2)

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> int:
        frame = obs[0]
        f = self._index
        port = self._turn_port(frame)
        more_thrust = frame[f["tau_u_prev"]] < self.cruise_thrust
        return (0 if port else 1) if more_thrust else (2 if port else 3)

    def _turn_port(self, frame: np.ndarray) -> bool:
        f = self._index
        if self.env.obs_mode == "paper":
            gx, gy = self.env.scenario.goal
            bearing = math.atan2(gy - frame[f["y"]], gx - frame[f["x"]]) - frame[f["psi"]]
            if frame[f["sigma"]] > 0.5:
                bearing += self.avoid_angle
            return wrap_angle(bearing) > 0
        ranges = frame[self._beams]
        if np.any(ranges[self._ahead] < self._react):
            # obstacle in front: turn toward the side whose nearest echo is farther away
            left = ranges[self._left].min(initial=np.inf)
            return left >= ranges[self._right].min(initial=np.inf)
        bearing = math.atan2(frame[f["goal_bearing_sin"]], frame[f["goal_bearing_cos"]])
        return bearing > 0


# --- ModelPredictiveController ----------------------------------------------------------------

# Echo map (fixed by construction, not tuned):
CANDIDATES_PER_ECHO = 19  # centre candidates per echo, on the half circle beyond it (10 deg)
FIT_TOLERANCE = 0.15  # m: a centre fits an obstacle's echoes when all lie r_0 +- this from it
FREE_BEAM_FRAMES = 4  # the frames whose echo-less beams rule centres out
FREE_BEAM_SHRINK = 0.1  # m: ...tested against a disc this much smaller (grazing beams, odometry)
FREE_BEAM_TOLERANCE = 0.05  # m: ...and only when the beam would have hit this much nearer
ECHO_CELL = 0.1  # m: one echo point kept per cell of this grid
CLUSTER_LINK = 1.0  # m: echoes closer than this are one obstacle (their surfaces are >= 2 m apart)
VIEW_RADIUS = 6.0  # m: centre candidates farther away cannot matter within the horizon
RING_NODES = 8  # route-map nodes round each obstacle
# Planner:
COLLISION_PENALTY = 1000.0  # per predicted point inside a collision disc
REACH_BONUS = 1000.0  # for a plan that enters the goal disc
GOAL_MARGIN = 0.1  # m: a plan reaches the goal this far inside its disc
SPEED_PENALTY = 50.0  # per step and m/s above max_speed


class ModelPredictiveController:
    """Plans with the vessel model against the obstacles its sonar implies (relative mode).

    It uses what the learned policy observes -- the obs array: goal distance and bearing, u, v,
    r, the previous thrusts, the beam ranges, and the stacked previous frames -- plus what a
    designer knows: the layout of that array, the action table, the vessel model's coefficients
    (read from the env's FMU; the disturbance gain is *not* read) and the task's constants (the
    obstacle radius r_0 and the collision and goal distances 2 r_0). It never reads the
    scenario or the true pose. Each step:

    1. **Odometry.** The heading since the episode began is integrated from the observed
       velocities: each interval's change is the model's prediction from the previous frame
       under the thrusts applied, corrected by half the yaw-rate error it ends with. The vessel's
       position then follows exactly from the goal distance and bearing, in a frame centred on
       the goal. A new episode is recognised when the stack does not continue the last one
       (its first observation has zero-padded history); ``reset()`` forces it. So call
       ``predict`` once per step, in order (asking again about the same observation is
       harmless).
    2. **Echo map.** A beam's range is the distance to the first obstacle *surface* (radius
       r_0) along it, so a collision disc (2 r_0 round the centre) begins r_0 beyond an echo.
       Every echo is thus a point on an obstacle surface; the points are kept
       for the whole episode (one per 10 cm cell). Points within 1 m of each other are one
       obstacle. Its centre candidates lie r_0 beyond each of its points (a half circle of
       them); a candidate survives if it is r_0 +- 0.15 m from *all* the obstacle's points and
       no echo-less beam of the last 4 frames passes through its disc. One echo leaves an arc
       of candidates; several pin the centre down (median error ~8 cm).
    3. **Route map.** A visibility graph round the obstacles (each a disc of the collision
       distance + ``route_inflate`` + the spread of its candidates, 8 nodes round it) gives the
       cost-to-go to the goal from any point: the length of the shortest way round them. From
       inside an inflated disc only the way out is open, so the route never sends the vessel
       deeper into a gap it judges too narrow.
    4. **Search.** A beam search over action sequences, ``horizon`` steps deep, keeping the
       ``width`` best after each expansion, simulates each sequence with the calm-water model
       (one RK4 step per 0.5 s interval) plus the generalised force that explains the last
       frames' velocity changes (the disturbance, estimated from the observations). A sequence
       scores its penalties -- ``COLLISION_PENALTY`` per predicted point (step ends and
       midpoints) inside a collision disc of any candidate centre, ``w_clear`` per m of
       clearance under ``margin``, ``SPEED_PENALTY`` per m/s of surge above ``max_speed`` --
       plus the cost-to-go from its end and ``w_heading`` per rad between its final heading
       and the route's first leg; entering the goal disc earns ``REACH_BONUS``. The first
       action of the best sequence is applied.

    ``max_speed`` is the main trade-off: the sonar sees 3 m, an obstacle between two beams may
    show only ~2 m off, and a vessel much above ~1.2 m/s can no longer turn clear of it, while
    a slower one runs out of the 50 steps.

    The defaults were tuned by ``benchmarks/tune_baseline.py`` (coordinate descent, the full
    table there) on 100 random scenarios of its own stream (not training's, not validation's),
    calm and disturbed, by success (goal entered, no collision in the 50 steps):

    ==============  =======  ===================================================
    parameter       default  searched
    ==============  =======  ===================================================
    max_speed       0.9      0.8, 0.9, 1.0, 1.1, 1.15, 1.2, 1.3 m/s
    route_inflate   0.15     0.05, 0.15, 0.3, 0.5 m
    margin          0.15     0.05, 0.15, 0.3, 0.5 m
    w_clear         10       10, 20, 40 per m
    w_heading       0.5      0.25, 0.5, 1.0 m per rad
    horizon         6        6, 8, 10 steps
    width           32       (not searched)
    ==============  =======  ===================================================

    There it succeeds in 0.98 of the calm and 1.00 of the disturbed episodes (0.00 collided;
    RuleBasedController: 0.31 and 0.32). About 5 ms a step on one core.
    """

    def __init__(
        self,
        env,
        *,
        max_speed: float = 0.9,
        horizon: int = 6,
        width: int = 32,
        margin: float = 0.15,
        w_clear: float = 10.0,
        w_heading: float = 0.5,
        route_inflate: float = 0.15,
        estimate_disturbance: bool = True,
    ):
        inner: VesselAvoidEnv = env.unwrapped
        if inner.obs_mode != "relative":
            raise ValueError(
                f"ModelPredictiveController needs obs_mode='relative' (goal bearing and sonar "
                f"beams); this env has obs_mode={inner.obs_mode!r}"
            )
        self.max_speed = checks.positive("max_speed", max_speed)
        self.horizon = checks.count("horizon", horizon)
        self.width = checks.count("width", width)
        self.margin = checks.non_negative("margin", margin)
        self.w_clear = checks.non_negative("w_clear", w_clear)
        self.w_heading = checks.non_negative("w_heading", w_heading)
        self.route_inflate = checks.non_negative("route_inflate", route_inflate)
        self.estimate_disturbance = bool(estimate_disturbance)

        self.model = VesselModel.from_plant(inner.plant)
        self._index = {name: i for i, name in enumerate(inner.features)}
        self._beams = np.array([i for i, n in enumerate(inner.features) if n.startswith("sonar_")])
        self.sonar_range = inner.sonar_range
        self.dt = inner.control_interval
        self.thrust_range = inner.thrust_range
        signs = np.array(ACTIONS)
        self._thrust_steps = signs[:, 0] * inner.delta_thrust
        self._rudder = signs[:, 1] * inner.rudder_moment
        self.echoes = _EchoMap(np.asarray(inner.beam_angles), inner.sonar_range)
        self._last_frame: np.ndarray | None = None
        self._heading = 0.0  # since the episode began
        self._position = (0.0, 0.0)  # in the goal-centred frame

    def reset(self) -> None:
        """Forget the episode: the echo map and the heading."""
        self.echoes.reset()
        self._last_frame = None
        self._heading = 0.0

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> int:
        obs = np.asarray(obs)
        frame = obs[0].astype(np.float64)
        f = self._index
        d = frame[f["goal_distance"]]
        goal = (d * frame[f["goal_bearing_cos"]], d * frame[f["goal_bearing_sin"]])  # body frame
        intervals = self._intervals(obs)
        if self._advance(obs, intervals):
            # the vessel in the goal-centred frame, from the goal vector
            c, s = math.cos(self._heading), math.sin(self._heading)
            position = (-(c * goal[0] - s * goal[1]), -(s * goal[0] + c * goal[1]))
            self.echoes.add(position, self._heading, frame[self._beams] * self.sonar_range)
            self._position = position
        centres, obstacles, spread = self._obstacles_in_body_frame()
        route = _RouteMap(goal, obstacles, 2 * OBSTACLE_RADIUS + self.route_inflate + spread)
        return self._search(frame, goal, centres, route, self._disturbance(intervals))

    def _intervals(self, obs: np.ndarray):
        """The intervals between consecutive stacked frames, newest first, up to the zero
        padding before an episode's first frame: the model's prediction from each interval's
        start under the thrusts its end reports (one vectorised step), and the u, v, r observed
        at its end. None without history."""
        f = self._index
        frames = obs.astype(np.float64)
        valid = 0
        while valid + 1 < len(frames) and frames[valid + 1].any():
            valid += 1
        if valid == 0:
            return None
        before, after = frames[1 : valid + 1], frames[:valid]
        zero = np.zeros(valid)
        state = (zero, zero, zero, before[:, f["u"]], before[:, f["v"]], before[:, f["r"]])
        thrusts = (after[:, f["tau_u_prev"]], after[:, f["tau_r_prev"]])
        predicted = self.model.step(state, *thrusts, self.dt)
        observed = (after[:, f["u"]], after[:, f["v"]], after[:, f["r"]])
        return predicted, observed

    def _advance(self, obs: np.ndarray, intervals) -> bool:
        """Updates the heading; False when ``obs`` is the last observation again."""
        continues = len(obs) > 1 and self._last_frame is not None
        if continues and np.array_equal(obs[1], self._last_frame) and intervals is not None:
            # the model's heading change over the last interval, plus half the yaw-rate error
            # it ends with (an unmodelled moment, grown over the interval)
            predicted, observed = intervals
            psi, r_predicted, r_observed = predicted[2][0], predicted[5][0], observed[2][0]
            self._heading += float(psi + 0.5 * (r_observed - r_predicted) * self.dt)
        elif self._last_frame is not None and np.array_equal(obs[0], self._last_frame):
            return False
        else:  # not the continuation of the last stack: a new episode
            self.reset()
        self._last_frame = obs[0].copy()
        return True

    def _disturbance(self, intervals) -> tuple[float, float, float]:
        """The mean generalised force (surge, sway, yaw) the model lacks to explain the velocity
        changes between the stacked frames; zero without history or when not estimated."""
        if not self.estimate_disturbance or intervals is None:
            return (0.0, 0.0, 0.0)
        predicted, observed = intervals
        pairs = zip(observed, predicted[3:], strict=True)
        rates = [float(np.mean(o - p)) / self.dt for o, p in pairs]
        return self.model.force(*rates)

    def _obstacles_in_body_frame(self):
        """Centre candidates (2, M) and per obstacle its mean centre (2, K) and spread (K,)."""
        candidates, means, spread = self.echoes.obstacles()
        c, s = math.cos(self._heading), math.sin(self._heading)
        px, py = self._position

        def to_body(points):
            rx, ry = points[0] - px, points[1] - py
            return np.stack([c * rx + s * ry, -s * rx + c * ry])

        candidates = to_body(candidates)
        candidates = candidates[:, np.hypot(*candidates) < VIEW_RADIUS]
        return candidates, to_body(means), spread

    def _search(self, frame, goal, centres, route, disturbance) -> int:
        f = self._index
        gx, gy = goal
        collision = 2 * OBSTACLE_RADIUS
        lo, hi = self.thrust_range
        state = _state(frame[f["u"]], frame[f["v"]], frame[f["r"]])
        thrust = np.array([frame[f["tau_u_prev"]]])
        first = np.zeros(1, dtype=int)
        penalty = np.zeros(1)
        reach_time = np.full(1, np.inf)
        score = np.zeros(1)
        for k in range(self.horizon):
            n = len(thrust)
            state = tuple(np.repeat(a, 4) for a in state)
            actions = np.tile(np.arange(4), n)
            first = actions if k == 0 else np.repeat(first, 4)
            thrust = np.clip(np.repeat(thrust, 4) + self._thrust_steps[actions], lo, hi)
            penalty, reach_time = np.repeat(penalty, 4), np.repeat(reach_time, 4)
            x0, y0 = state[0], state[1]
            state = self.model.step(state, thrust, self._rudder[actions], self.dt, disturbance)
            x, y, psi, u = state[:4]
            penalty = penalty + SPEED_PENALTY * np.maximum(0.0, u - self.max_speed)
            for qx, qy, t in ((0.5 * (x0 + x), 0.5 * (y0 + y), k + 0.5), (x, y, k + 1.0)):
                if centres.shape[1]:
                    gaps = np.hypot(qx[:, None] - centres[0], qy[:, None] - centres[1]).min(1)
                    clearance = gaps - collision
                    penalty = penalty + self.w_clear * np.maximum(0.0, self.margin - clearance)
                    penalty = penalty + COLLISION_PENALTY * (clearance < 0.0)
                inside = np.hypot(gx - qx, gy - qy) < GOAL_TOLERANCE - GOAL_MARGIN
                reach_time = np.where(inside & np.isinf(reach_time), t, reach_time)
            last = k == self.horizon - 1
            if len(thrust) <= self.width and not last:
                continue  # nothing to prune yet, so nothing to score
            to_go, leg = route.cost_to_go(x, y)
            score = penalty + to_go + self.w_heading * np.abs(wrap_angle(leg - psi))
            reached = np.isfinite(reach_time)
            # a plan that reaches the goal is scored by when, and by staying near it after
            near = np.hypot(gx - x, gy - y)
            score = np.where(reached, penalty - REACH_BONUS + reach_time + near, score)
            if not last and len(score) > self.width:
                keep = np.argpartition(score, self.width)[: self.width]
                state = tuple(a[keep] for a in state)
                thrust, first, penalty = thrust[keep], first[keep], penalty[keep]
                reach_time, score = reach_time[keep], score[keep]
        return int(first[np.argmin(score)])


class _EchoMap:
    """Echo points (obstacle surface samples) of the episode in the goal-centred frame, and the
    obstacle centres they imply (see ``ModelPredictiveController``, step 2)."""

    def __init__(self, beam_angles: np.ndarray, sonar_range: float):
        self.beam_angles, self.sonar_range = beam_angles, sonar_range
        self._frames: deque = deque(maxlen=FREE_BEAM_FRAMES)
        offsets = np.linspace(-math.pi / 2, math.pi / 2, CANDIDATES_PER_ECHO)
        self._offsets = offsets
        self.reset()

    def reset(self) -> None:
        self._frames.clear()
        self.points = np.zeros((2, 0))
        self._directions = np.zeros(0)  # of the beam that saw each point
        self._cells: set[tuple[int, int]] = set()

    def add(self, position: tuple[float, float], heading: float, ranges: np.ndarray) -> None:
        """One frame: the vessel's position and heading, and its beam ranges [m]."""
        angles = heading + self.beam_angles
        self._frames.append((position, angles, ranges))
        hit = ranges < self.sonar_range - 1e-6
        x = position[0] + ranges[hit] * np.cos(angles[hit])
        y = position[1] + ranges[hit] * np.sin(angles[hit])
        cells = np.round(np.stack([x, y]) / ECHO_CELL).astype(np.int64).T
        new = []
        for i, cell in enumerate(map(tuple, cells)):
            if cell not in self._cells:
                self._cells.add(cell)
                new.append(i)
        if new:
            self.points = np.concatenate([self.points, np.stack([x[new], y[new]])], axis=1)
            self._directions = np.concatenate([self._directions, angles[hit][new]])

    def obstacles(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centre candidates (2, M); per obstacle the mean candidate (2, K) and the largest
        distance of a candidate from it (K,)."""
        candidates, means, spread = [np.zeros((2, 0))], [], []
        free = self._free_beams()
        for members in self._clusters():
            points = self.points[:, members]
            angles = self._directions[members][:, None] + self._offsets
            cx = (points[0][:, None] + OBSTACLE_RADIUS * np.cos(angles)).ravel()
            cy = (points[1][:, None] + OBSTACLE_RADIUS * np.sin(angles)).ravel()
            distances = np.hypot(cx[:, None] - points[0], cy[:, None] - points[1])
            misfit = np.abs(distances - OBSTACLE_RADIUS).max(axis=1)
            keep = misfit < FIT_TOLERANCE  # the beams are checked for these only: cheaper
            keep[keep] = self._consistent(cx[keep], cy[keep], *free)
            if not keep.any():  # noisy points: the best-fitting consistent candidates
                misfit = misfit + 1.0 * ~self._consistent(cx, cy, *free)
                keep = misfit <= misfit.min() + 0.05
            found = np.stack([cx[keep], cy[keep]])
            mean = found.mean(axis=1)
            candidates.append(found)
            means.append(mean)
            spread.append(float(np.hypot(*(found - mean[:, None])).max()))
        means = np.array(means).T.reshape(2, -1)
        return np.concatenate(candidates, axis=1), means, np.array(spread)

    def _clusters(self) -> list[np.ndarray]:
        """Indices of the points of each obstacle: connected within ``CLUSTER_LINK``."""
        n = self.points.shape[1]
        if n == 0:
            return []
        x, y = self.points
        linked = np.hypot(x[:, None] - x, y[:, None] - y) < CLUSTER_LINK
        label = np.arange(n)
        while True:  # each point takes the smallest label among its links until none changes
            smaller = np.where(linked, label[None, :], n).min(axis=1)
            if np.array_equal(smaller, label):
                break
            label = smaller
        return [np.flatnonzero(label == value) for value in np.unique(label)]

    def _free_beams(self):
        """Origins, angles and ranges of every beam of the recent frames, flat."""
        if not self._frames:
            return np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0)
        ox = np.concatenate([np.full(len(a), p[0]) for p, a, _ in self._frames])
        oy = np.concatenate([np.full(len(a), p[1]) for p, a, _ in self._frames])
        angles = np.concatenate([a for _, a, _ in self._frames])
        ranges = np.concatenate([r for _, _, r in self._frames])
        return ox, oy, angles, ranges

    def _consistent(self, cx, cy, ox, oy, angles, ranges) -> np.ndarray:
        """Whether a disc round each centre leaves every beam its reading: none would have
        echoed nearer. The disc is shrunk a little, for grazing beams and odometry errors."""
        if len(angles) == 0:
            return np.ones(len(cx), dtype=bool)
        dx, dy = np.cos(angles)[:, None], np.sin(angles)[:, None]
        rx, ry = cx[None, :] - ox[:, None], cy[None, :] - oy[:, None]
        along = rx * dx + ry * dy
        radius = OBSTACLE_RADIUS - FREE_BEAM_SHRINK
        half_chord_sq = radius**2 - (rx * rx + ry * ry - along**2)
        root = np.sqrt(np.maximum(half_chord_sq, 0.0))
        hit = (half_chord_sq >= 0.0) & (along + root >= 0.0)
        echo = np.where(hit, np.maximum(along - root, 0.0), np.inf)
        return np.all(echo >= ranges[:, None] - FREE_BEAM_TOLERANCE, axis=0)


class _RouteMap:
    """Cost-to-go to the goal round discs (centres (2, K), radii (K,)): a visibility graph of
    ``RING_NODES`` nodes round each disc and the goal, solved once; a point's cost-to-go is the
    shortest of its straight legs to a visible node plus that node's distance to the goal."""

    def __init__(self, goal: tuple[float, float], centres: np.ndarray, radii: np.ndarray):
        self.goal, self.cx, self.cy = goal, centres[0], centres[1]
        self.radii = np.asarray(radii, dtype=float).reshape(len(self.cx))
        gx, gy = goal
        if len(self.cx) == 0:
            self.nx, self.ny, self.to_goal = np.array([gx]), np.array([gy]), np.zeros(1)
            return
        angles = np.linspace(0.0, 2.0 * math.pi, RING_NODES, endpoint=False)
        # a ring whose polygon edges stay outside its disc, a little beyond
        ring = self.radii[:, None] / math.cos(math.pi / RING_NODES) * 1.02
        nx = (self.cx[:, None] + ring * np.cos(angles)).ravel()
        ny = (self.cy[:, None] + ring * np.sin(angles)).ravel()
        inside = (np.hypot(nx[:, None] - self.cx, ny[:, None] - self.cy) < self.radii).any(1)
        nx, ny = np.append(nx[~inside], gx), np.append(ny[~inside], gy)
        blocked = _segments_blocked(
            nx[:, None, None], ny[:, None, None], nx[None, :, None], ny[None, :, None],
            self.cx, self.cy, self.radii,
        ).any(axis=2)  # fmt: skip
        edges = np.where(blocked, np.inf, np.hypot(nx[:, None] - nx, ny[:, None] - ny))
        to_goal = edges[:, -1].copy()  # the goal is the last node
        to_goal[-1] = 0.0
        for _ in range(len(nx)):  # Bellman-Ford: at most one relaxation per node
            shorter = np.minimum(to_goal, (edges + to_goal[None, :]).min(axis=1))
            if np.array_equal(shorter, to_goal):
                break
            to_goal = shorter
        self.nx, self.ny, self.to_goal = nx, ny, to_goal

    def cost_to_go(self, px: np.ndarray, py: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per point: the cost-to-go [m] and the direction of its first leg [rad]."""
        dx, dy = self.nx[None, :] - px[:, None], self.ny[None, :] - py[:, None]
        legs = np.hypot(dx, dy)
        if len(self.cx):
            # closest approach of each leg p -> node to each centre c, from dot products
            # (the hot loop of the search: cheaper than _segments_blocked)
            cx, cy = self.cx, self.cy
            pc = px[:, None] * cx + py[:, None] * cy  # (points, discs)
            pp = px * px + py * py
            nc = self.nx[:, None] * cx + self.ny[:, None] * cy  # (nodes, discs)
            pn = px[:, None] * self.nx + py[:, None] * self.ny  # (points, nodes)
            length_sq = legs * legs + 1e-12
            along = nc[None] - pc[:, None, :] - (pn - pp[:, None])[:, :, None]  # (c - p).(n - p)
            t = np.clip(along / length_sq[:, :, None], 0.0, 1.0)
            own_sq = np.maximum(pp[:, None] - 2.0 * pc + cx * cx + cy * cy, 0.0)  # |p - c|^2
            closest_sq = own_sq[:, None, :] - t * (2.0 * along - t * length_sq[:, :, None])
            # from inside an inflated disc only the way out is open: its radius shrinks to
            # just under the point's own distance from the centre
            radii = np.clip(np.minimum(self.radii, np.sqrt(own_sq) - 0.05), 0.0, None)
            blocked = (closest_sq < (radii * radii)[:, None, :]).any(axis=2)
            legs = np.where(blocked, np.inf, legs)
        total = legs + self.to_goal[None, :]
        best = np.argmin(total, axis=1)
        rows = np.arange(len(px))
        cost, heading = total[rows, best], np.arctan2(dy[rows, best], dx[rows, best])
        # nowhere visible (boxed in): straight at the goal, with a detour allowance
        lost = np.isinf(cost)
        gx, gy = self.goal
        cost = np.where(lost, np.hypot(gx - px, gy - py) + 10.0, cost)
        heading = np.where(lost, np.arctan2(gy - py, gx - px), heading)
        return cost, heading


def _segments_blocked(ax, ay, bx, by, cx, cy, radius):
    """Whether the segment a -> b passes within ``radius`` of the centre c (broadcasting)."""
    dx, dy = bx - ax, by - ay
    t = np.clip(((cx - ax) * dx + (cy - ay) * dy) / (dx * dx + dy * dy + 1e-12), 0.0, 1.0)
    ex, ey = ax + t * dx - cx, ay + t * dy - cy
    return ex * ex + ey * ey < radius * radius


def _state(u: float, v: float, r: float) -> tuple:
    """A one-element state array tuple at the body-frame origin."""
    return tuple(np.array([float(a)]) for a in (0.0, 0.0, 0.0, u, v, r))
