"""A privileged model-predictive controller: the beam search of ``ModelPredictiveController`` on
the true layout, from the true state, over the commands still pending, with the true
disturbance. It is the teacher the shipped policy is distilled from (``cdrloa.training.distill``)
and a ceiling beside the planner + tracker that holds under actuation delay.

What it reads (``Truth``): the scenario (every obstacle, the goal), the plant's state and clock,
the loop's timing (the command in force and those issued but not yet acting, the actuation
delay) and the disturbance gain (eq. 11 is a known function of time). From the observation it
reads only the previous thrust, the one its action changes. Each decision:

1. **Look ahead over the delay.** The decision acts ``actuation_delay`` s from now; until then
   the commands already issued act, in order. The vessel model integrates the true state
   through them (one RK4 step per piece of the schedule) with the disturbance, so the search
   starts where the vessel will be when its first action takes effect.
2. **Route map** on the true obstacles (collision discs inflated by ``route_inflate``), built
   once per scenario.
3. **Search** (``cdrloa.control.search``) from there, keeping the best ``width / 4`` sequences
   of each first action so that every action keeps a score: ``scores(obs)`` returns them (lower
   is better), which a student can learn as soft targets.

``assume_delays`` (each up to one control interval) makes it a teacher that is not told the
delay, like a student without the delay among its inputs: for each assumed delay d it searches
from where the vessel will be once the command issued last has held for d s, and scores an
action by the mean over the delays.

Sensor latency does not reach it: it reads the true state, not the sensors. Settings were chosen
on the tuning stream (certified and cluttered layouts, delays up to 0.6 s, disturbance gains up
to 1.5): 100 % of the episodes there, against 47 % for the planner + tracker at a 0.5 s delay.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..env.observation import ObservationConfig
from ..plant.model import VesselModel, eq11_disturbance
from ..util import checks
from .route_map import RouteMap
from .search import GOAL_MARGIN, ActionSearch, SearchSettings, action_scores, one_state
from .truth import Truth, observation_config


class PrivilegedMPC:
    """Plans on the true scenario and state over the pending commands (privileged)."""

    def __init__(
        self,
        observation: ObservationConfig,
        model: VesselModel,
        control_interval: float,
        truth: Truth,
        *,
        max_speed: float = 1.1,
        horizon: int = 6,
        width: int = 48,
        margin: float = 0.3,
        w_clear: float = 10.0,
        w_heading: float = 0.5,
        route_inflate: float = 0.3,
        assume_delays: Sequence[float] | None = None,
    ):
        observation = observation_config(observation, "PrivilegedMPC")
        if not isinstance(model, VesselModel):
            raise TypeError(f"model must be a VesselModel, got {model!r}")
        if not isinstance(truth, Truth):
            raise TypeError(f"truth must be a Truth, got {truth!r}")
        self.search = SearchSettings(horizon, width, max_speed, margin, w_clear, w_heading)
        self.route_inflate = checks.non_negative("route_inflate", route_inflate)
        self.dt = checks.positive("control_interval", control_interval)
        self.assume_delays = check_assumed_delays(assume_delays, self.dt)
        self.model, self.truth = model, truth
        self._tau_u = observation.features.index("tau_u_prev")
        self._beam = ActionSearch.for_observation(
            model, self.search, self.dt, observation, per_action=True
        )
        self._route_for: object = None
        self._route: RouteMap | None = None

    @classmethod
    def from_env(cls, env, **kwargs) -> PrivilegedMPC:
        """The teacher for ``env`` (a ``VesselAvoidEnv``, wrapped or not): its observation
        layout, control interval, the vessel model of its FMU and its truth."""
        inner = env.unwrapped
        model = VesselModel.from_plant(inner.plant)
        truth = Truth.of_env(env)
        return cls(inner.observation_config, model, inner.control_interval, truth, **kwargs)

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> int:
        return int(np.argmin(self.scores(obs)))

    def scores(self, obs: np.ndarray) -> np.ndarray:
        """Per action, the score of its best sequence (lower is better; +inf: none kept)."""
        scenario = self.truth.scenario()
        if scenario is None:
            raise RuntimeError("call env.reset() before asking the teacher")
        obstacles = scenario.obstacle_array()
        gain = float(self.truth.disturbance_gain())
        disturbance = _scaled_eq11(gain)
        timing = self.truth.timing()
        now = float(self.truth.time())
        state = self.truth.state()

        def search(start: tuple, acts_at: float) -> np.ndarray:
            first, score = self._beam.run(
                start,
                float(np.asarray(obs)[0][self._tau_u]),
                obstacles[:, :2].T,
                2.0 * obstacles[:, 2],
                scenario.goal,
                scenario.goal_tolerance - GOAL_MARGIN,
                self._route_map(scenario, obstacles),
                disturbance,
                acts_at,
            )
            return action_scores(first, score)

        if self.assume_delays is None:
            delay = timing.actuation_delay if timing is not None else 0.0
            return search(self._ahead(state, now, timing, disturbance), now + delay)
        last = timing.last_issued if timing is not None else (0.0, 0.0)
        # a delay d <= one interval: the command issued last acts now and holds for d s
        rows = [
            search(self._hold(state, now, last, d, disturbance), now + d)
            for d in self.assume_delays
        ]
        return np.mean(rows, axis=0)  # +inf where an action has no sequence under some delay

    def _ahead(self, state, now: float, timing, disturbance) -> tuple:
        """The true state when the next command acts: the model over the issued commands."""
        s = one_state(*state)
        if timing is None or not timing.actuation_delay:
            return s
        elapsed, command = 0.0, timing.in_force
        for wait, tau_u, tau_r in (*timing.pending(), (timing.actuation_delay, None, None)):
            if wait > elapsed:
                s = self.model.step(s, *command, wait - elapsed, disturbance, now + elapsed)
                elapsed = wait
            command = (tau_u, tau_r)
        return s

    def _hold(self, state, now: float, command, seconds: float, disturbance) -> tuple:
        """The true state after ``command`` has acted for ``seconds`` from ``now``."""
        s = one_state(*state)
        if seconds:
            s = self.model.step(s, *command, seconds, disturbance, now)
        return s

    def _route_map(self, scenario, obstacles: np.ndarray) -> RouteMap:
        if self._route_for is not scenario:
            radii = 2.0 * obstacles[:, 2] + self.route_inflate
            self._route = RouteMap(scenario.goal, obstacles[:, :2].T, radii)
            self._route_for = scenario
        return self._route


def check_assumed_delays(delays, interval: float) -> tuple[float, ...] | None:
    """``assume_delays`` checked: None, or a non-empty list of delays within one interval."""
    if delays is None:
        return None
    if isinstance(delays, (str, bytes)) or not isinstance(delays, Sequence) or not delays:
        raise ValueError(f"assume_delays = {delays!r} must be a non-empty list of seconds")
    out = tuple(checks.non_negative("assume_delays", d) for d in delays)
    if max(out) > interval:
        raise ValueError(
            f"assume_delays = {list(delays)} must lie within one control interval ({interval:g} s)"
        )
    return out


def _scaled_eq11(gain: float):
    """The FMU's disturbance force at time t, as a function (a zero force when calm)."""
    if gain == 0.0:
        return (0.0, 0.0, 0.0)

    def force(t: float) -> tuple[float, float, float]:
        return tuple(gain * f for f in eq11_disturbance(t))

    return force
