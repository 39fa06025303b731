"""A rule-based controller over the four actions: the floor a learned policy must beat.

It steers the rudder toward the goal bearing, holds the thrust around a cruise level and reacts
to the sonar: in paper mode (binary sigma only) it aims ``avoid_angle`` to starboard of the goal
while an obstacle is detected; in relative mode it turns away from the side whose beams read
closer. The training guide of the ``paper`` presets (``TrainConfig.guide = "rule_based"``).
"""

from __future__ import annotations

import math

import numpy as np

from ..env.observation import ObservationConfig
from ..util import checks
from ..world.geometry import wrap_angle
from .truth import Truth, observation_config


class RuleBasedController:
    """Steers for the goal and turns from the sonar; ``predict(obs) -> action``.

    ``observation``: the layout of the observations it will be given. In paper mode the
    observation holds the pose but not the goal, so the controller reads the goal of the true
    scenario from ``truth`` (required there); in relative mode it needs nothing else.
    ``from_env(env)`` builds one for a ``VesselAvoidEnv``."""

    def __init__(
        self,
        observation: ObservationConfig,
        *,
        truth: Truth | None = None,
        cruise_thrust: float = 15.0,
        avoid_angle: float = -math.pi / 3,
        react_range: float = 3.0,
    ):
        self.observation = observation_config(observation, "RuleBasedController")
        if observation.obs_mode == "paper" and truth is None:
            raise ValueError(
                "RuleBasedController in paper mode steers for the goal, which the paper "
                "observation does not hold: pass truth= (the true scenario's goal)"
            )
        self.truth = truth
        self.cruise_thrust = cruise_thrust
        self.avoid_angle = avoid_angle  # heading offset from the goal while sigma = 1 (paper mode)
        react_range = checks.positive("react_range", react_range)  # m
        # relative mode: an echo ahead nearer than react_range [m] (the paper's r_d) is one to
        # turn from; a longer sonar does not make the rule turn from farther away (at 5 m it
        # turned from whatever it saw ahead and timed out in ~90 % of the layouts)
        self._react = min(1.0, react_range / observation.sonar_range)  # in normalised range
        features = observation.features
        self._index = {name: i for i, name in enumerate(features)}
        beams = [i for i, name in enumerate(features) if name.startswith("sonar_")]
        self._beams = np.array(beams, dtype=int)
        angles = self._beam_angles = observation.beam_angles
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

    @classmethod
    def from_env(cls, env, **kwargs) -> RuleBasedController:
        """The controller for ``env`` (a ``VesselAvoidEnv``, wrapped or not): its observation
        layout and, for paper mode, its true scenario's goal."""
        return cls(env.unwrapped.observation_config, truth=Truth.of_env(env), **kwargs)

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> int:
        frame = obs[0]
        f = self._index
        port = self._turn_port(frame)
        more_thrust = frame[f["tau_u_prev"]] < self.cruise_thrust
        return (0 if port else 1) if more_thrust else (2 if port else 3)

    def _turn_port(self, frame: np.ndarray) -> bool:
        f = self._index
        if self.observation.obs_mode == "paper":
            gx, gy = self.truth.scenario().goal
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
