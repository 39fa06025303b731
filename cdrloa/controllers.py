"""A rule-based controller over the same four actions: the classical floor a learned policy must
beat. It steers the rudder toward the goal bearing, holds the thrust around a cruise level and
reacts to the sonar: in paper mode (binary sigma only) it aims ``avoid_angle`` to starboard of
the goal while an obstacle is detected; in relative mode it turns away from the side whose
beams read closer."""

from __future__ import annotations

import math

import numpy as np

from .env import VesselAvoidEnv
from .geometry import wrap_angle


class RuleBasedController:
    def __init__(self, env, cruise_thrust: float = 15.0, avoid_angle: float = -math.pi / 3):
        self.env: VesselAvoidEnv = env.unwrapped
        self.cruise_thrust = cruise_thrust
        self.avoid_angle = avoid_angle  # heading offset from the goal while sigma = 1 (paper mode)
        features = self.env.features
        self._index = {name: i for i, name in enumerate(features)}
        beams = [i for i, name in enumerate(features) if name.startswith("sonar_")]
        self._beams = np.array(beams, dtype=int)
        self._beam_angles = self.env.beam_angles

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
        ahead = np.abs(self._beam_angles) < math.pi / 2
        if np.any(ranges[ahead] < 1.0):
            # obstacle in front: turn toward the side whose nearest echo is farther away
            left = ahead & (self._beam_angles > 0)
            right = ahead & (self._beam_angles < 0)
            return ranges[left].min(initial=np.inf) >= ranges[right].min(initial=np.inf)
        bearing = math.atan2(frame[f["goal_bearing_sin"]], frame[f["goal_bearing_cos"]])
        return bearing > 0
