"""Gymnasium obstacle-avoidance environment over the vessel FMU (``cdrloa/VesselAvoid-v0``).

The FMU (through ``cdrloa.plant``) integrates the vessel; obstacles, sonar, goal and reward
live here. Paper mode (the default) follows eqs. (12), (16), (32), (33) and Algorithm 1:

- frame ``[sigma, u, v, r, x, y, psi, tau_u(t-1), tau_r(t-1)]`` with sigma the binary sonar flag
  (any obstacle surface within ``sonar_range`` r_d) and psi wrapped to [-pi, pi); the
  observation stacks the current frame and T_p = 3 previous ones, newest first, zero-padded at
  the start of an episode: shape (4, 9), float32;
- ``Discrete(4)`` actions, see ``ACTIONS``: thrust tau_u(t) = tau_u(t-1) +- delta_thrust
  (5 N), rudder moment tau_r(t) = +-rudder_moment (5 N·m), tau_u(0) = tau_r(0) = 0. The thrust
  saturates at the documented ``thrust_range`` (default [-10, 30] N: the propeller's limits);
  ``info["thrust_saturated"]`` says when a step hit a limit;
- ``max_steps`` T_c = 50 control steps of ``control_interval`` 0.5 s end an episode by
  truncation; collision and goal terminate it only when asked (``terminate_on_collision``,
  ``terminate_on_goal``), because the paper runs fixed-length control sequences.

Timing (``cdrloa.plant.timing``): ``actuation_delay`` d makes each command act d s after its
control instant, ``sensor_latency`` l makes the pose sensors see the vessel l s late; both, and
the ``disturbance`` gain, may be fixed or drawn per episode from a range ``(low, high)``
(``info`` at reset reports the episode's values).

``obs_mode="relative"`` replaces the absolute pose with what generalises across scenarios: goal
distance, sin/cos of the goal bearing in the body frame, u, v, r, the previous thrusts, and a
ring of ``n_beams`` sonar ranges (normalised by r_d), again stacked 4 deep.

The observation itself (sensors, frames, stack, thrust integration) is ``cdrloa.env.observation``,
shared with the evaluation and the deployed runtime; this module adds the plant, the scenario,
the reward and the episode.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..plant.timing import LoopTiming, check_delay
from ..plant.vessel import Plant
from ..util import checks
from ..world.layouts import resolve_scenario
from ..world.scenario import Scenario
from .conditions import Drawn
from .observation import (
    ACTIONS,
    ObservationConfig,
    ObservationPipeline,
    measure,
)
from .reward import make_reward

# reset(options=...) keys that fix a condition for one episode instead of drawing it
RESET_CONDITIONS = ("actuation_delay", "sensor_latency", "disturbance")


class VesselAvoidEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(
        self,
        scenario: str | Scenario = "paper",
        disturbance: bool | float | tuple[float, float] = False,
        reward: str = "basic",
        reward_weights: Mapping[str, float] | None = None,
        obs_mode: str = "paper",
        *,
        control_interval: float = 0.5,
        max_steps: int = 50,
        history: int = 3,
        sonar_range: float = 3.0,
        n_beams: int = 16,
        delta_thrust: float = 5.0,
        rudder_moment: float = 5.0,
        thrust_range: tuple[float, float] = (-10.0, 30.0),
        end_speed_floor: float = 0.1,
        terminate_on_collision: bool = False,
        terminate_on_goal: bool = False,
        shaping_gamma: float | None = None,
        actuation_delay: float | tuple[float, float] = 0.0,
        sensor_latency: float | tuple[float, float] = 0.0,
        fmu_path: str | None = None,
        render_mode: str | None = None,
    ):
        self._scenario_spec = resolve_scenario(scenario)
        self.disturbance = Drawn.parse("disturbance", _gain_setting(disturbance), _gain)
        self.actuation_delay = Drawn.parse("actuation_delay", actuation_delay, check_delay)
        self.sensor_latency = Drawn.parse("sensor_latency", sensor_latency, check_delay)
        self.disturbance_gain = self.disturbance.low  # the episode's, once reset
        # shaping_gamma: gamma_s of the potential-based shaping terms (reward "goal"); None: 1
        gamma_s = 1.0 if shaping_gamma is None else shaping_gamma
        self.reward_fn = make_reward(reward, reward_weights, end_speed_floor, gamma_s)
        config = ObservationConfig(
            obs_mode=obs_mode,
            history=history,
            sonar_range=sonar_range,
            n_beams=n_beams,
            delta_thrust=delta_thrust,
            rudder_moment=rudder_moment,
            thrust_range=thrust_range,
        )
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode = {render_mode!r} must be None or 'rgb_array'")
        self.observation_config, self.render_mode = config, render_mode
        self.control_interval = checks.positive("control_interval", control_interval)
        self.max_steps = checks.count("max_steps", max_steps)
        # the observation settings, validated and normalised by the config
        self.obs_mode, self.history, self.n_beams = config.obs_mode, config.history, config.n_beams
        self.sonar_range, self.thrust_range = config.sonar_range, config.thrust_range
        self.delta_thrust, self.rudder_moment = config.delta_thrust, config.rudder_moment
        self.terminate_on_collision = bool(terminate_on_collision)
        self.terminate_on_goal = bool(terminate_on_goal)

        self.beam_angles = config.beam_angles
        self.features = config.features
        low, high, scale = config.feature_bounds()
        rows = config.frames
        self.observation_space = spaces.Box(
            np.tile(low, (rows, 1)), np.tile(high, (rows, 1)), dtype=np.float32
        )
        self.action_space = spaces.Discrete(len(ACTIONS))
        # typical magnitude of each feature, for normalisation inside the Q-network
        self.observation_scale = scale
        # the port-starboard reflection of an observation, for mirror augmentation (relative
        # observations only: the paper's absolute pose has no such symmetry)
        self.observation_mirror = config.mirror() if config.obs_mode == "relative" else None

        self.plant = Plant(
            fmu_path,
            step_size=self.control_interval,
            parameters={"disturbance_gain": self.disturbance_gain},
        )
        self._check_actuator_limits()
        self._pipeline = ObservationPipeline(config)
        self.timing = LoopTiming(self.control_interval)
        self._renderer = None
        self.scenario: Scenario | None = None

    def _check_actuator_limits(self) -> None:
        """Fail at construction, not mid-episode, when the actions exceed the FMU's inputs."""
        for name, lo, hi in (
            ("tau_u", *self.thrust_range),
            ("tau_r", -self.rudder_moment, self.rudder_moment),
        ):
            var = self.plant.variables[name]
            if lo < float(var.min) or hi > float(var.max):
                setting = "thrust_range" if name == "tau_u" else "rudder_moment"
                self.plant.close()
                raise ValueError(
                    f"{setting} reaches [{lo:g}, {hi:g}] but the FMU's {name} accepts "
                    f"[{float(var.min):g}, {float(var.max):g}]"
                )

    # --- episode --------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self._ensure_open()
        super().reset(seed=seed)
        options = dict(options or {})
        spec = resolve_scenario(options.pop("scenario")) if "scenario" in options else None
        # conditions given for this episode replace their draw (and draw nothing)
        fixed = {k: options.pop(k) for k in RESET_CONDITIONS if k in options}
        if options:
            known = ["scenario", *RESET_CONDITIONS]
            raise ValueError(f"unknown reset options {sorted(options)}; known: {known}")
        spec = spec if spec is not None else self._scenario_spec
        self.scenario = spec if isinstance(spec, Scenario) else spec(self.np_random)
        self._obstacles = self.scenario.obstacle_array()
        self._goal = np.asarray(self.scenario.goal, dtype=float)
        delay, latency, gain = (
            check(f"options[{name!r}]", _gain_setting(fixed[name]))
            if name in fixed
            else drawn.draw(self.np_random)
            for name, drawn, check in (
                ("actuation_delay", self.actuation_delay, check_delay),
                ("sensor_latency", self.sensor_latency, check_delay),
                ("disturbance", self.disturbance, _gain),
            )
        )
        if (delay, latency) != (self.timing.actuation_delay, self.timing.sensor_latency):
            self.timing = LoopTiming(self.control_interval, delay, latency)
        parameters = None if gain == self.disturbance_gain else {"disturbance_gain": gain}
        self.disturbance_gain = gain
        sx, sy, spsi = self.scenario.start
        state = self.plant.reset(
            initial_state={"x": sx, "y": sy, "psi": spsi}, parameters=parameters
        )
        self.timing.reset(state)
        self._pipeline.reset()
        self._steps = 0
        self._trajectory = [(sx, sy, spsi)]
        self._sonar_flags = []
        self._controls = []
        obs, info = self._observe(state, state)
        info.update(actuation_delay=delay, sensor_latency=latency, disturbance_gain=gain)
        self._path_length = 0.0
        return obs, info

    def step(self, action):
        self._ensure_open()
        if not self.action_space.contains(action):
            raise ValueError(f"action = {action!r} is not in {self.action_space}")
        if self.scenario is None:
            raise RuntimeError("call reset() before step()")
        tau_u, tau_r, saturated = self._pipeline.act(int(action))
        x0, y0 = self._trajectory[-1][:2]
        state, sensed = self.timing.step(self.plant, tau_u, tau_r)
        self._steps += 1
        self._trajectory.append((state[0], state[1], state[2]))
        self._controls.append((tau_u, tau_r))
        self._path_length += math.hypot(state[0] - x0, state[1] - y0)

        previous = self._distance, self._clearance
        obs, info = self._observe(state, sensed)
        terms = self.reward_fn.terms(
            info["distance_to_goal"],
            info["collided"],
            info["reached"],
            state[3],
            state[4],
            clearance=info["min_clearance"],
            previous=previous,
        )
        reward = self.reward_fn.total(terms)
        info.update(
            reward_terms=terms,
            reward_weights=dict(self.reward_fn.weights),
            thrust_saturated=saturated,
            path_length=self._path_length,
        )
        terminated = (self.terminate_on_collision and info["collided"]) or (
            self.terminate_on_goal and info["reached"]
        )
        truncated = self._steps >= self.max_steps and not terminated
        return obs, float(reward), bool(terminated), bool(truncated), info

    def _observe(self, state: np.ndarray, sensed: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        """Measures the true ``state`` (the outcome) and the ``sensed`` one (the sensors; the
        same array without latency), pushes the frame; returns the observation and the
        measured part of info."""
        where = (self._obstacles, self._goal, self.scenario.goal_tolerance)
        m = measure(self.observation_config, state, *where)
        seen = m if sensed is state else measure(self.observation_config, sensed, *where)
        obs = self._pipeline.observe(seen.sensors)
        self._sonar_flags.append(seen.sigma)
        # the shaping terms' state before the next step
        self._distance, self._clearance = m.distance_to_goal, m.min_clearance
        info = {
            "distance_to_goal": m.distance_to_goal,
            "min_clearance": m.min_clearance,
            "collided": m.collided,
            "reached": m.reached,
            "sonar": seen.sigma,
            "step": self._steps,
            "time": self.plant.time,
            "tau_u": self._pipeline.tau_u,
            "tau_r": self._pipeline.tau_r,
            "u": float(state[3]),
            "v": float(state[4]),
            "sensors": seen.sensors,  # measure's own array: nobody else holds it
        }
        return obs, info

    # --- rendering and clean-up -------------------------------------------------------------

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self.scenario is None:
            raise RuntimeError("call reset() before render()")
        from .render import FrameRenderer

        if self._renderer is None:
            self._renderer = FrameRenderer()
        return self._renderer.render(
            obstacles=self._obstacles,
            goal=tuple(self._goal),
            goal_tolerance=self.scenario.goal_tolerance,
            trajectory=np.asarray(self._trajectory),
            sonar_range=self.sonar_range,
            sonar_flags=np.asarray(self._sonar_flags),
            title=f"step {self._steps}/{self.max_steps}",
            bounds=self._view_bounds(),
        )

    def _view_bounds(self) -> tuple[float, float, float, float]:
        """A square view of the scenario and the path, on a 5 m grid: it changes rarely, so the
        renderer can reuse its drawn axes."""
        points = np.vstack([self._obstacles[:, :2], self._goal, self.trajectory[:, :2]])
        margin = self.sonar_range + 1.0
        lo = np.floor((points.min(axis=0) - margin) / 5.0) * 5.0
        hi = np.ceil((points.max(axis=0) + margin) / 5.0) * 5.0
        side = float(np.max(hi - lo))
        return (lo[0], lo[0] + side, lo[1], lo[1] + side)

    @property
    def trajectory(self) -> np.ndarray:
        """Poses (x, y, psi) of the current episode, start first."""
        return np.asarray(self._trajectory)

    @property
    def controls(self) -> np.ndarray:
        """Commanded (tau_u, tau_r) per step of the current episode (with an actuation delay
        each acts that much later)."""
        return np.asarray(self._controls).reshape(-1, 2)

    def _ensure_open(self) -> None:
        if getattr(self, "plant", None) is None:  # close() released the FMU
            raise RuntimeError("the environment is closed; make a new one")

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if getattr(self, "plant", None) is not None:
            self.plant.close()
            self.plant = None


def _gain_setting(disturbance: object) -> object:
    """``disturbance`` with a bool as its gain: True is the paper's (1), False calm (0)."""
    if isinstance(disturbance, bool):
        return 1.0 if disturbance else 0.0
    return disturbance


def _gain(name: str, value: object) -> float:
    gain = checks.non_negative(name, value)
    if gain > 100.0:
        raise ValueError(f"{name} = {value!r} must be a bool or a gain in [0, 100]")
    return gain
