"""The per-step observation, pure (numpy + math): what the env, the evaluation, the closed-loop
validator and the tests of the C runtime all share, so that they cannot drift apart.

A step is split where a deployed controller splits it:

1. ``measure``: the *raw sensors* from the vessel state and the scenario (sonar, goal, speeds),
   plus the geometric outcome (clearance, collision, goal) that only a simulation knows;
2. ``frame_from_sensors``: the network frame from the sensors and the thrusts applied in the
   previous interval -- the part a runtime on the vessel computes;
3. ``FrameStack`` stacks frames newest first; ``apply_action`` turns a discrete action into
   thrusts. ``ObservationPipeline`` holds the stack and the thrusts, the only state.

Driving a policy::

    p = ObservationPipeline(config)
    p.reset()
    obs = p.observe(measure(config, state, obstacles, goal, tol).sensors)
    while ...:
        tau_u, tau_r, _ = p.act(policy(obs))
        state = plant.step(tau_u, tau_r)
        obs = p.observe(measure(config, state, obstacles, goal, tol).sensors)

Paper mode follows eqs. (12), (16), (32), (33) and Algorithm 1 of the paper; relative mode swaps
the absolute pose for what generalises across scenarios (see ``ObservationConfig``).
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..util import checks
from ..world import geometry
from .mirror import ObservationMirror

# (thrust change sign, rudder sign) per action: 0 = more thrust + port (counter-clockwise)
# rudder, 1 = more thrust + starboard rudder, 2 = less thrust + port, 3 = less thrust + starboard
ACTIONS = ((1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0))
PAPER_FEATURES = ("sigma", "u", "v", "r", "x", "y", "psi", "tau_u_prev", "tau_r_prev")
RELATIVE_FEATURES = (
    "goal_distance",
    "goal_bearing_sin",
    "goal_bearing_cos",
    "u",
    "v",
    "r",
    "tau_u_prev",
    "tau_r_prev",
)  # + sonar_0..sonar_{K-1}
# psi as the plant gives it, not wrapped: the frame wraps it
PAPER_SENSORS = ("sigma", "u", "v", "r", "x", "y", "psi")
# goal_bearing = atan2(goal_y - y, goal_x - x) - psi, not wrapped (only its sin and cos are used);
# followed by range_0..range_{K-1}, the beam ranges in metres
RELATIVE_SENSORS = ("goal_distance", "goal_bearing", "u", "v", "r")
SPEED_LIMIT, YAW_RATE_LIMIT, POSITION_LIMIT = 50.0, 50.0, 1.0e6  # the FMU's output bounds


@dataclass(frozen=True)
class ObservationConfig:
    """What the observation and the action table depend on; validated on construction.

    - ``obs_mode``: "paper" (sigma, u, v, r, x, y, psi, previous thrusts) or "relative" (goal
      distance, sin/cos of the goal bearing in the body frame, u, v, r, previous thrusts, and
      ``n_beams`` sonar ranges normalised by ``sonar_range``);
    - ``history``: T_p previous frames stacked under the current one;
    - ``sonar_range``: r_d, the detection radius of sigma and the reach of the beams [m];
    - ``delta_thrust``: thrust change per action, ΔF_u [N]; ``rudder_moment``: F_r [N·m];
    - ``thrust_range``: where the thrust saturates [N] (the propeller's limits).
    """

    obs_mode: str = "paper"
    history: int = 3
    sonar_range: float = 3.0
    n_beams: int = 16
    delta_thrust: float = 5.0
    rudder_moment: float = 5.0
    thrust_range: tuple[float, float] = (-10.0, 30.0)

    def __post_init__(self):
        if self.obs_mode not in ("paper", "relative"):
            raise ValueError(f"obs_mode = {self.obs_mode!r} must be 'paper' or 'relative'")
        try:
            lo, hi = (float(t) for t in self.thrust_range)
        except (TypeError, ValueError):
            lo = hi = math.nan
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= 0.0 <= hi and lo < hi):
            raise ValueError(
                f"thrust_range = {self.thrust_range!r} must be finite with lo <= 0 <= hi"
            )
        normalised = {
            "history": checks.integer("history", self.history, minimum=0),
            "sonar_range": checks.positive("sonar_range", self.sonar_range),
            "n_beams": checks.count("n_beams", self.n_beams),
            "delta_thrust": checks.positive("delta_thrust", self.delta_thrust),
            "rudder_moment": checks.positive("rudder_moment", self.rudder_moment),
            "thrust_range": (lo, hi),
        }
        for name, value in normalised.items():
            object.__setattr__(self, name, value)

    @property
    def frames(self) -> int:
        """Rows of the observation: the current frame and ``history`` previous ones."""
        return self.history + 1

    @cached_property
    def beam_angles(self) -> np.ndarray:
        """Body-frame beam directions [rad], dead astern first, counter-clockwise (read-only)."""
        angles = np.linspace(-math.pi, math.pi, self.n_beams, endpoint=False)
        angles.setflags(write=False)
        return angles

    @cached_property
    def sensor_names(self) -> tuple[str, ...]:
        if self.obs_mode == "paper":
            return PAPER_SENSORS
        return (*RELATIVE_SENSORS, *(f"range_{k}" for k in range(self.n_beams)))

    @cached_property
    def features(self) -> tuple[str, ...]:
        if self.obs_mode == "paper":
            return PAPER_FEATURES
        return (*RELATIVE_FEATURES, *(f"sonar_{k}" for k in range(self.n_beams)))

    @property
    def n_sensors(self) -> int:
        return len(self.sensor_names)

    @property
    def n_features(self) -> int:
        return len(self.features)

    def mirror(self) -> ObservationMirror:
        """The port-starboard reflection of a relative frame and of the actions: the goal
        bearing, sway, yaw rate and rudder change sign, beam k (at angle a_k) swaps with the beam
        at -a_k, and each action with the one of the opposite rudder. Paper mode has none: its
        absolute x, y, psi are not reflected with the vessel."""
        if self.obs_mode != "relative":
            raise ValueError(
                f"obs_mode = {self.obs_mode!r} has no mirror symmetry (the absolute pose does not "
                "reflect with the vessel); mirror augmentation needs obs_mode = 'relative'"
            )
        flipped = {"goal_bearing_sin", "v", "r", "tau_r_prev"}
        index = {name: j for j, name in enumerate(self.features)}
        k = self.n_beams
        order = [
            index[f"sonar_{(k - int(name[6:])) % k}"] if name.startswith("sonar_") else j
            for j, name in enumerate(self.features)
        ]
        signs = [-1.0 if name in flipped else 1.0 for name in self.features]
        actions = [ACTIONS.index((thrust, -rudder)) for thrust, rudder in ACTIONS]
        return ObservationMirror(tuple(order), tuple(signs), tuple(actions))

    def feature_bounds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per feature (low, high, typical scale), float32: the observation space's bounds and
        the normalisation inside the Q-network."""
        lo_t, hi_t = self.thrust_range
        f_r = self.rudder_moment
        table = {  # feature: (low, high, typical scale)
            "sigma": (0.0, 1.0, 1.0),
            "x": (-POSITION_LIMIT, POSITION_LIMIT, 10.0),
            "y": (-POSITION_LIMIT, POSITION_LIMIT, 10.0),
            "psi": (-math.pi, math.pi, math.pi),
            "goal_distance": (0.0, 2.0 * math.sqrt(2.0) * POSITION_LIMIT, 10.0),
            "goal_bearing_sin": (-1.0, 1.0, 1.0),
            "goal_bearing_cos": (-1.0, 1.0, 1.0),
            "u": (-SPEED_LIMIT, SPEED_LIMIT, 1.0),
            "v": (-SPEED_LIMIT, SPEED_LIMIT, 0.5),
            "r": (-YAW_RATE_LIMIT, YAW_RATE_LIMIT, 1.0),
            "tau_u_prev": (lo_t, hi_t, max(abs(lo_t), hi_t)),
            "tau_r_prev": (-f_r, f_r, f_r),
            **{f"sonar_{k}": (0.0, 1.0, 1.0) for k in range(self.n_beams)},
        }
        low, high, scale = (
            np.array([table[f][i] for f in self.features], np.float32) for i in range(3)
        )
        return low, high, scale


@dataclass(frozen=True)
class Measurement:
    """What the geometry gives at one instant: the sensors (in ``sensor_names`` order) and the
    outcome the reward and the metrics need, which no sensor on the vessel provides."""

    sensors: np.ndarray  # float64 (n_sensors,)
    distance_to_goal: float
    min_clearance: float  # to the nearest collision boundary, negative inside it
    collided: bool
    reached: bool
    sigma: float  # the binary sonar flag, in both modes


def measure(
    config: ObservationConfig,
    state,
    obstacles: np.ndarray,
    goal,
    goal_tolerance: float,
) -> Measurement:
    """Sensors and outcome for ``state`` = (x, y, psi, u, v, r) among ``obstacles`` ((N, 3)
    centre x, y and radius) with the goal disc at ``goal`` (x, y)."""
    x, y, psi, u, v, r = (float(s) for s in state)
    dists = geometry.centre_distances(x, y, obstacles)
    sigma = geometry.sonar_flag(dists, obstacles, config.sonar_range)
    dx, dy = float(goal[0]) - x, float(goal[1]) - y
    goal_distance = math.hypot(dx, dy)
    if config.obs_mode == "paper":
        sensors = np.array((sigma, u, v, r, x, y, psi))
    else:
        bearing = math.atan2(dy, dx) - psi
        ranges = geometry.sonar_ranges(x, y, psi, obstacles, config.beam_angles, config.sonar_range)
        sensors = np.concatenate(((goal_distance, bearing, u, v, r), ranges))
    clearance = geometry.clearance(dists, obstacles)
    return Measurement(
        sensors=sensors,
        distance_to_goal=goal_distance,
        min_clearance=clearance,
        collided=clearance < 0.0,
        reached=goal_distance < goal_tolerance,
        sigma=sigma,
    )


def frame_from_sensors(
    config: ObservationConfig, sensors: np.ndarray, tau_u_prev: float, tau_r_prev: float
) -> np.ndarray:
    """The network frame, float64 (n_features,), from the sensors and the thrusts applied in the
    previous control interval:

    - paper: (sigma, u, v, r, x, y, wrap_angle(psi), tau_u_prev, tau_r_prev);
    - relative: (d, sin b, cos b, u, v, r, tau_u_prev, tau_r_prev, *ranges / sonar_range).
    """
    sensors = np.asarray(sensors, dtype=np.float64)
    if sensors.shape != (config.n_sensors,):
        raise ValueError(
            f"sensors have shape {sensors.shape}; {config.obs_mode} mode wants "
            f"({config.n_sensors},): {', '.join(config.sensor_names)}"
        )
    if config.obs_mode == "paper":
        sigma, u, v, r, x, y, psi = sensors.tolist()
        return np.array((sigma, u, v, r, x, y, geometry.wrap_angle(psi), tau_u_prev, tau_r_prev))
    d, bearing, u, v, r = sensors[:5].tolist()
    frame = np.empty(config.n_features)
    frame[:8] = (d, math.sin(bearing), math.cos(bearing), u, v, r, tau_u_prev, tau_r_prev)
    frame[8:] = sensors[5:] / config.sonar_range
    return frame


def apply_action(
    config: ObservationConfig, action: int, tau_u_prev: float
) -> tuple[float, float, bool]:
    """(tau_u, tau_r, saturated) for a discrete action (see ``ACTIONS``): the thrust moves by
    ±delta_thrust from the previous one and saturates at ``thrust_range`` (``saturated`` says it
    did); the rudder moment is ±rudder_moment, independent of the past."""
    try:
        index = operator.index(action)
    except TypeError:
        index = -1
    if not 0 <= index < len(ACTIONS):
        raise ValueError(f"action = {action!r} must be an integer in [0, {len(ACTIONS)})")
    thrust_sign, rudder_sign = ACTIONS[index]
    lo, hi = config.thrust_range
    wanted = tau_u_prev + thrust_sign * config.delta_thrust
    tau_u = min(max(wanted, lo), hi)
    return tau_u, rudder_sign * config.rudder_moment, wanted != tau_u


class FrameStack:
    """The last ``frames`` frames, newest first, float32, zero-padded until it has filled."""

    def __init__(self, frames: int, n_features: int):
        self.array = np.zeros((frames, n_features), dtype=np.float32)

    def reset(self) -> None:
        self.array.fill(0.0)

    def push(self, frame: np.ndarray) -> None:
        """Shifts the older frames down one row (the oldest drops out) and puts ``frame`` on
        top, cast to float32."""
        self.array[1:] = self.array[:-1]
        self.array[0] = frame


class ObservationPipeline:
    """The stateful part of the observation: the frame stack and the thrusts last applied.

    ``observe`` pairs the sensors with the thrusts applied over the interval that led to them
    (0 at reset), as the paper's tau(t-1) features."""

    def __init__(self, config: ObservationConfig):
        self.config = config
        self.stack = FrameStack(config.frames, config.n_features)
        self.reset()

    def reset(self) -> None:
        """Zero stack, zero thrusts: call before observing an episode's initial state."""
        self.stack.reset()
        self._tau_u = self._tau_r = 0.0

    @property
    def tau_u(self) -> float:
        return self._tau_u

    @property
    def tau_r(self) -> float:
        return self._tau_r

    def observe(self, sensors: np.ndarray) -> np.ndarray:
        """Pushes the frame of ``sensors`` and the current thrusts; returns the stack (a copy)."""
        self.stack.push(frame_from_sensors(self.config, sensors, self._tau_u, self._tau_r))
        return self.stack.array.copy()

    def act(self, action: int) -> tuple[float, float, bool]:
        """Applies a discrete action: returns and keeps (tau_u, tau_r); third, whether the
        thrust saturated."""
        tau_u, tau_r, saturated = apply_action(self.config, action, self._tau_u)
        self._tau_u, self._tau_r = tau_u, tau_r
        return tau_u, tau_r, saturated
