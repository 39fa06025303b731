"""A model-predictive controller over the four actions, from the sonar and the vessel model
alone: the strongest non-privileged floor a learned policy must beat (relative mode only; see
``ModelPredictiveController``)."""

from __future__ import annotations

import math

import numpy as np

from ..env.observation import ObservationConfig
from ..plant.model import VesselModel
from ..util import checks
from ..world.scenario import GOAL_TOLERANCE, OBSTACLE_RADIUS
from .echo_map import EchoMap
from .route_map import RouteMap
from .search import GOAL_MARGIN, ActionSearch, SearchSettings, best_action, one_state
from .truth import observation_config

VIEW_RADIUS = 6.0  # m: centre candidates farther away cannot matter within the horizon


class ModelPredictiveController:
    """Plans with the vessel model against the obstacles its sonar implies (relative mode).

    It uses what the learned policy observes -- the obs array: goal distance and bearing, u, v,
    r, the previous thrusts, the beam ranges, and the stacked previous frames -- plus what a
    designer knows, given as arguments: the layout of that array (``observation``), the action
    table, the vessel model (``model``: the FMU's coefficients; the disturbance gain is *not*
    read), the ``control_interval`` and the task's constants (the obstacle radius r_0 and the
    collision and goal distances 2 r_0). It never reads the scenario or the true pose
    (``from_env(env)`` builds it for an env). Each step:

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

    ``actuation_delay`` (a design constant, like the model; at most one control interval): the
    commands act that long after they are issued. The controller then predicts each interval
    with the command issued an instant earlier for its first ``actuation_delay`` seconds, and
    plans from where the vessel will be when the command it issues now acts. Left at 0 under a
    delay, it plans as if every command acted at once.

    ``max_speed`` is the main trade-off: the sonar sees 3 m, an obstacle between two beams may
    show only ~2 m off, and a vessel much above ~1.2 m/s can no longer turn clear of it, while
    a slower one runs out of the 50 steps.

    The defaults were tuned by ``research/tune_baseline.py`` (coordinate descent, the full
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
        observation: ObservationConfig,
        model: VesselModel,
        control_interval: float,
        *,
        max_speed: float = 0.9,
        horizon: int = 6,
        width: int = 32,
        margin: float = 0.15,
        w_clear: float = 10.0,
        w_heading: float = 0.5,
        route_inflate: float = 0.15,
        estimate_disturbance: bool = True,
        actuation_delay: float = 0.0,
    ):
        observation = observation_config(observation, "ModelPredictiveController")
        if observation.obs_mode != "relative":
            raise ValueError(
                f"ModelPredictiveController needs obs_mode='relative' (goal bearing and sonar "
                f"beams); this observation has obs_mode={observation.obs_mode!r}"
            )
        self.search = SearchSettings(horizon, width, max_speed, margin, w_clear, w_heading)
        self.route_inflate = checks.non_negative("route_inflate", route_inflate)
        self.estimate_disturbance = bool(estimate_disturbance)

        if not isinstance(model, VesselModel):
            raise TypeError(f"model must be a VesselModel, got {model!r}")
        self.observation = observation
        self.model = model
        features = observation.features
        self._index = {name: i for i, name in enumerate(features)}
        self._beams = np.array([i for i, n in enumerate(features) if n.startswith("sonar_")])
        self.sonar_range = observation.sonar_range
        self.dt = checks.positive("control_interval", control_interval)
        self.actuation_delay = checks.non_negative("actuation_delay", actuation_delay)
        if self.actuation_delay > self.dt:
            raise ValueError(
                f"actuation_delay = {actuation_delay!r} s: the controller models delays up to "
                f"one control interval ({self.dt:g} s)"
            )
        self.thrust_range = observation.thrust_range
        self._beam = ActionSearch.for_observation(model, self.search, self.dt, observation)
        self.echoes = EchoMap(np.asarray(observation.beam_angles), observation.sonar_range)
        self._last_frame: np.ndarray | None = None
        self._heading = 0.0  # since the episode began
        self._position = (0.0, 0.0)  # in the goal-centred frame

    @classmethod
    def from_env(cls, env, **kwargs) -> ModelPredictiveController:
        """The controller for ``env`` (a ``VesselAvoidEnv``, wrapped or not): its observation
        layout, its control interval and the vessel model of its FMU (coefficients read from
        the FMU; the disturbance gain is not read)."""
        inner = env.unwrapped
        model = VesselModel.from_plant(inner.plant)
        return cls(inner.observation_config, model, inner.control_interval, **kwargs)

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
        route = RouteMap(goal, obstacles, 2 * OBSTACLE_RADIUS + self.route_inflate + spread)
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
        d = self.actuation_delay
        if d:  # the command issued an instant earlier acts for the interval's first d seconds
            earlier = (before[:, f["tau_u_prev"]], before[:, f["tau_r_prev"]])
            state = self.model.step(state, *earlier, d)
        predicted = self.model.step(state, *thrusts, self.dt - d) if d < self.dt else state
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
        state = one_state(0.0, 0.0, 0.0, frame[f["u"]], frame[f["v"]], frame[f["r"]])
        previous = (frame[f["tau_u_prev"]], frame[f["tau_r_prev"]])
        if self.actuation_delay:  # plan from where the vessel is when this command acts
            state = self.model.step(state, *previous, self.actuation_delay, disturbance)
        first, score = self._beam.run(
            state,
            previous[0],
            centres,
            2 * OBSTACLE_RADIUS,
            goal,
            GOAL_TOLERANCE - GOAL_MARGIN,
            route,
            disturbance,
        )
        return best_action(first, score)
