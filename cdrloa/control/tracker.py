"""A privileged planner + tracker over the four actions: the ceiling a learned policy is held to.

``PathTrackerController`` has ``RuleBasedController``'s interface (``predict(obs) -> action``)
but is *privileged*: it is given a ``Truth`` (``cdrloa.control.truth``), and at the first step of
each episode it plans on the true scenario (with ``cdrloa.world.planner.plan_path``) and it
steers with the plant's true state (position, heading, velocities and yaw rate), not with what
the observation holds. From the observation it reads only ``tau_u_prev`` (in both obs
modes), the thrust it is changing. So it works alike in paper and relative mode, and with the
disturbance on, since it closes the loop on the true pose whatever pushes the vessel.

- Plan: the widest of ``margins`` whose path is at most ``max_path_length`` long (a wide berth
  where there is room; in a gap, about half its width, which centres the path in it), else the
  shortest path found. The default 20 m is below the 24 m the vessel covers in an episode even
  disturbed (5th percentile, see ``cdrloa.world.planner``), leaving time for the wider berth. The
  plan ends on the goal disc's rim; tracking goes on to the centre.
- Steering, pure pursuit: aim at the point ``lookahead`` m along the path beyond the vessel's
  projection on it; rudder to port when heading error - ``yaw_damping`` * r > 0. Every action
  has the rudder hard over, so the rudder decides only which way the heading moves next: fitted
  on the FMU, one step changes the heading by ~0.40 r + 0.19 (rudder sign) rad, so the sign
  that brings the heading error nearer zero by the end of the step is the sign of e - 0.4 r.
- Thrust: toward ``cruise_thrust``; toward ``turn_thrust`` while the heading error exceeds
  ``turn_angle`` (a slow vessel turns tighter: the start, sharp corners); toward
  ``approach_thrust`` over the last ``approach_distance`` m to the goal centre, so that the
  vessel does not coast through the disc.
- At the goal: the episode runs its 50 steps and a collision after the goal still fails it, so
  the vessel keeps station: it steers for the goal centre, and raises the thrust (up to
  ``hold_thrust``) only when that turns its velocity toward ``hold_gain`` * (offset to the
  centre), else lowers it, reversing if need be, to brake.

Tuning: on the tuning stream ``np.random.default_rng([0, TUNING_TAG])`` (``tuning_scenarios``),
which neither training (the env's ``np_random``, seeded with the episode seed) nor validation
(``[SEED, HELD_OUT_TAG]``) draws from: 200 certified scenarios, calm and disturbed. A
hand-picked start (lookahead 1.5 m, yaw damping 0.5, margins 0.6/0.3/0.05 m, thrust cut at the goal)
collided in 10-14 % of episodes: cutting corners into obstacles, and coasting through the goal
disc into an obstacle beyond it. The margin chain, the approach slow-down and the station
keeping fixed those; then one parameter at a time was swept around the defaults
(``research/planner_ceiling.py --sections tune``, table in
``research/results/generalisation/planner.md``): the defaults sit on a plateau of 200/200 calm and
disturbed (lookahead 2.5-3 m, yaw damping 0.4-0.5, cruise 20 N; 25 N collides in 4-9 %). A
corner slow-down (turn thrust when the path ahead bends sharply) was tried and dropped: it
stalls the disturbed vessel. The defaults, checked on 1000 further scenarios (``[1,
TUNING_TAG]``): 998 / 1000 calm, 1000 / 1000 disturbed; the two failures are S-bends through a
gap where the vessel lags the first bend and leaves the second on the wrong side.
"""

from __future__ import annotations

import math

import numpy as np

from ..env.observation import ObservationConfig
from ..util import checks
from ..world.geometry import wrap_angle
from ..world.planner import Plan, plan_path
from .truth import Truth, observation_config

# widest first; fine steps so that in a gap the chosen path runs near its middle
TRACKING_MARGINS = (1.0, 0.8, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1, 0.05)


class PathTrackerController:
    """Plans on the true scenario, then tracks the plan with the true state (privileged)."""

    def __init__(
        self,
        observation: ObservationConfig,
        truth: Truth,
        *,
        margins: tuple[float, ...] = TRACKING_MARGINS,
        max_path_length: float = 20.0,
        lookahead: float = 2.5,
        yaw_damping: float = 0.4,
        cruise_thrust: float = 20.0,
        turn_thrust: float = 5.0,
        turn_angle: float = 1.0,
        approach_distance: float = 4.0,
        approach_thrust: float = 10.0,
        hold_thrust: float = 15.0,
        hold_gain: float = 0.5,
    ):
        self.observation = observation_config(observation, "PathTrackerController")
        if not isinstance(truth, Truth):
            raise TypeError(
                f"truth must be a Truth (the episode's scenario and state), got {truth!r}"
            )
        self.truth = truth
        try:
            self.margins = tuple(checks.non_negative("margins", m) for m in margins)
        except TypeError:
            raise ValueError(f"margins = {margins!r} must be a sequence of numbers") from None
        if not self.margins:
            raise ValueError("margins = () must hold at least one margin")
        self.max_path_length = checks.non_negative(
            "max_path_length", max_path_length, allow_inf=True
        )
        self.lookahead = checks.non_negative("lookahead", lookahead)
        self.yaw_damping = checks.non_negative("yaw_damping", yaw_damping)
        self.turn_angle = checks.non_negative("turn_angle", turn_angle)
        self.approach_distance = checks.non_negative("approach_distance", approach_distance)
        self.hold_gain = checks.non_negative("hold_gain", hold_gain)
        self.cruise_thrust = checks.number("cruise_thrust", cruise_thrust)
        self.turn_thrust = checks.number("turn_thrust", turn_thrust)
        self.approach_thrust = checks.number("approach_thrust", approach_thrust)
        self.hold_thrust = checks.number("hold_thrust", hold_thrust)
        self._tau_u = observation.features.index("tau_u_prev")
        self.plan: Plan | None = None
        self._scenario = None
        self._last_time: float | None = None
        self._progress = 0.0

    @classmethod
    def from_env(cls, env, **kwargs) -> PathTrackerController:
        """The tracker for ``env`` (a ``VesselAvoidEnv``, wrapped or not): its observation
        layout and its truth (scenario, plant state, clock)."""
        return cls(env.unwrapped.observation_config, Truth.of_env(env), **kwargs)

    @property
    def progress(self) -> float:
        """How far along the current plan (m, toward the goal centre) the vessel has got."""
        return self._progress

    # --- the episode's plan ---------------------------------------------------------------

    def _new_episode(self) -> bool:
        """A reset happened since the last call: the plant's clock went back, or the scenario
        changed (``env.reset`` restarts the clock at 0)."""
        now = self.truth.time()
        new = self._last_time is None or now < self._last_time
        new = new or self.truth.scenario() is not self._scenario
        self._last_time = now
        return new

    def _replan(self) -> None:
        scenario = self.truth.scenario()
        if scenario is None:
            raise RuntimeError("call env.reset() before predict()")
        plans = []  # the widest margin that fits; the narrower ones only if it does not
        for margin in self.margins:
            plans.append(plan_path(scenario, margin=margin, max_path_length=self.max_path_length))
            if plans[-1].solvable:
                break
        self.plan = plans[-1] if plans[-1].solvable else min(plans, key=lambda p: p.length)
        self._scenario = scenario
        # without any path (the start inside even the last margin) the straight line it is
        route = self.plan.waypoints if self.plan.waypoints.shape[0] else [scenario.start[:2]]
        points = np.vstack([route, scenario.goal])
        points = points[np.r_[True, np.any(np.diff(points, axis=0) != 0.0, axis=1)]]
        self._points, self._seg = points, np.diff(points, axis=0)
        self._seg_len = np.hypot(*self._seg.T)
        self._seg_len_sq = np.maximum(self._seg_len**2, 1e-12)  # for the per-step projection
        self._s = np.concatenate([[0.0], np.cumsum(self._seg_len)])  # arc length at each point
        self._progress = 0.0
        self._reached = False

    # --- control ------------------------------------------------------------------------------

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> int:
        if self._new_episode():
            self._replan()
        x, y, psi, u, v, r = (float(value) for value in self.truth.state())
        scenario = self.truth.scenario()
        goal = scenario.goal
        self._reached |= math.hypot(goal[0] - x, goal[1] - y) < scenario.goal_tolerance
        tau_u = float(obs[0][self._tau_u])
        target = goal if self._reached else self._target(x, y)
        error = wrap_angle(math.atan2(target[1] - y, target[0] - x) - psi)
        if self._reached:
            more_thrust = self._hold(x, y, psi, u, v) and tau_u < self.hold_thrust
        else:
            more_thrust = tau_u < self._thrust_level(error)
        port = error - self.yaw_damping * r > 0.0
        return (0 if port else 1) if more_thrust else (2 if port else 3)

    def _thrust_level(self, error: float) -> float:
        near = float(self._s[-1]) - self._progress < self.approach_distance
        level = self.approach_thrust if near else self.cruise_thrust
        return min(level, self.turn_thrust) if abs(error) > self.turn_angle else level

    def _hold(self, x: float, y: float, psi: float, u: float, v: float) -> bool:
        """Station keeping: whether more thrust turns the velocity toward ``hold_gain`` *
        (offset to the goal centre)."""
        cos_psi, sin_psi = math.cos(psi), math.sin(psi)
        vx, vy = u * cos_psi - v * sin_psi, u * sin_psi + v * cos_psi
        gx, gy = self.truth.scenario().goal
        want_x, want_y = self.hold_gain * (gx - x) - vx, self.hold_gain * (gy - y) - vy
        return want_x * cos_psi + want_y * sin_psi > 0.0

    def _target(self, x: float, y: float) -> tuple[float, float]:
        """The point ``lookahead`` m along the path beyond the vessel's projection on it. The
        projection only moves forward, and only within reach of the last one, so a path that
        doubles back near the vessel cannot capture it."""
        rel = np.array((x, y)) - self._points[:-1]
        t = np.clip(np.einsum("ij,ij->i", rel, self._seg) / self._seg_len_sq, 0.0, 1.0)
        s = self._s[:-1] + t * self._seg_len
        distance = np.hypot(*(self._points[:-1] + t[:, None] * self._seg - (x, y)).T)
        window = (s >= self._progress - 0.5) & (s <= self._progress + 2.0 * self.lookahead)
        if window.any():
            best = int(np.argmin(np.where(window, distance, np.inf)))
            self._progress = max(self._progress, float(s[best]))
        return self._point_at(self._progress + self.lookahead)

    def _point_at(self, s: float) -> tuple[float, float]:
        s = min(max(s, 0.0), float(self._s[-1]))
        k = min(int(np.searchsorted(self._s, s, side="right")) - 1, len(self._seg_len) - 1)
        px, py = self._points[k] + (s - self._s[k]) / self._seg_len[k] * self._seg[k]
        return float(px), float(py)
