"""Environment step cost, side by side in one run.

1. ``cdrloa/VesselAvoid-v0`` ``env.step`` (FMU through cdrloa.plant, geometry and reward in Python);
2. the plant hot path alone (``Plant.step``) at the same control interval;
3. the same dynamics re-implemented in numpy, matrices per evaluation and RK4 with the same
   0.01 s sub-step, as native-Python peers (gym-auv style) do it.

Targets: env.step <= 5x the plant hot-path step, and >= 8x faster than the numpy version.
Run: `python benchmarks/bench_env.py`.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import cdrloa  # noqa: F401  (registers the environment)
from cdrloa.plant.vessel import Plant

sys.path.insert(0, str(Path(__file__).parent))
from report import update_section  # noqa: E402


class NumpyVessel:
    """Eqs. (1)-(11) in numpy, written the way native-Python vessel environments write them."""

    def __init__(self, parameters: dict[str, float], gain: float = 0.0, sub_step: float = 0.01):
        p = parameters
        self.p, self.gain, self.sub_step = p, gain, sub_step
        self.M = np.array(
            [
                [p["m"] - p["X_udot"], 0.0, 0.0],
                [0.0, p["m"] - p["Y_vdot"], p["m"] * p["xg"] - p["Y_rdot"]],
                [0.0, p["m"] * p["xg"] - p["N_vdot"], p["Iz"] - p["N_rdot"]],
            ]
        )
        self.Minv = np.linalg.inv(self.M)
        self.state = np.zeros(6)
        self.t = 0.0

    def derivative(self, t: float, s: np.ndarray, tau: np.ndarray) -> np.ndarray:
        p, M = self.p, self.M
        u, v, r = s[3:]
        c13 = -M[1, 1] * v - M[1, 2] * r
        c23 = M[0, 0] * u
        C = np.array([[0, 0, c13], [0, 0, c23], [-c13, -c23, 0]])
        D = np.array(
            [
                [-p["X_u"] - p["X_absu_u"] * abs(u) - p["X_uuu"] * u * u, 0, 0],
                [0, -p["Y_v"] - p["Y_absv_v"] * abs(v) - p["Y_absr_v"] * abs(r),
                 -p["Y_r"] - p["Y_absv_r"] * abs(v) - p["Y_absr_r"] * abs(r)],
                [0, -p["N_v"] - p["N_absv_v"] * abs(v) - p["N_absr_v"] * abs(r),
                 -p["N_r"] - p["N_absv_r"] * abs(v) - p["N_absr_r"] * abs(r)],
            ]
        )  # fmt: skip
        tw = np.array(
            [
                -2 * np.cos(0.5 * t) * np.cos(t) + 0.3 * np.cos(0.5 * t) * np.sin(0.5 * t) - 3,
                0.01 * np.sin(0.1 * t),
                0.6 * np.sin(1.1 * t) * np.cos(0.3 * t),
            ]
        )
        nu = s[3:]
        nu_dot = self.Minv @ (tau - C @ nu - D @ nu + self.gain * tw)
        psi = s[2]
        R = np.array([[np.cos(psi), -np.sin(psi), 0], [np.sin(psi), np.cos(psi), 0], [0, 0, 1]])
        return np.concatenate([R @ nu, nu_dot])

    def step(self, tau_u: float, tau_r: float, h: float) -> np.ndarray:
        tau = np.array([tau_u, 0.0, tau_r])
        n = max(1, math.ceil(h / self.sub_step - 1e-9))
        dt = h / n
        s, t = self.state, self.t
        for i in range(n):
            ti = t + i * dt
            k1 = self.derivative(ti, s, tau)
            k2 = self.derivative(ti + dt / 2, s + dt / 2 * k1, tau)
            k3 = self.derivative(ti + dt / 2, s + dt / 2 * k2, tau)
            k4 = self.derivative(ti + dt, s + dt * k3, tau)
            s = s + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        self.state, self.t = s, t + h
        return s


class NumpyAvoidEnv:
    """The paper-mode step of VesselAvoid-v0 over NumpyVessel (same geometry and reward)."""

    def __init__(self, env, plant: Plant):
        self.ref = env.unwrapped
        # the same coefficients the FMU runs with: its parameters' start values
        parameters = {n: float(plant.variables[n].start) for n in plant.parameter_names}
        self.vessel = NumpyVessel(parameters, gain=self.ref.disturbance_gain)
        self.tau_u = 0.0

    def step(self, action: int):
        ref = self.ref
        du, dr = ((1, 1), (1, -1), (-1, 1), (-1, -1))[action]
        lo, hi = ref.thrust_range
        self.tau_u = min(max(self.tau_u + du * ref.delta_thrust, lo), hi)
        s = self.vessel.step(self.tau_u, dr * ref.rudder_moment, ref.control_interval)
        obstacles = ref.scenario.obstacle_array()
        d = np.hypot(obstacles[:, 0] - s[0], obstacles[:, 1] - s[1])
        sigma = float(np.any(d - obstacles[:, 2] < ref.sonar_range))
        goal = np.hypot(ref.scenario.goal[0] - s[0], ref.scenario.goal[1] - s[1])
        collided = bool(np.any(d < 2 * obstacles[:, 2]))
        reward = -1.5 * goal - 30.0 * collided
        return np.array([sigma, *s[3:], *s[:3], self.tau_u, dr * ref.rudder_moment]), reward


def per_step_us(fn, n: int) -> float:
    start = time.perf_counter()
    for i in range(n):
        fn(i)
    return (time.perf_counter() - start) / n * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--no-write", action="store_true", help="do not update BENCHMARKS.md")
    args = parser.parse_args()

    env = gym.make("cdrloa/VesselAvoid-v0", disturbance=True)
    inner = env.unwrapped
    actions = np.random.default_rng(0).integers(0, 4, size=50)
    n = args.episodes * inner.max_steps

    def env_steps(i):
        if i % inner.max_steps == 0:
            env.reset(seed=i)
        env.step(int(actions[i % 50]))

    plant = Plant(step_size=inner.control_interval, parameters={"disturbance_gain": 1.0})

    def plant_steps(i):
        if i % inner.max_steps == 0:
            plant.reset()
        plant.step(10.0, 5.0 if actions[i % 50] % 2 == 0 else -5.0)

    env.reset(seed=0)
    numpy_env = NumpyAvoidEnv(env, plant)

    def numpy_steps(i):
        if i % inner.max_steps == 0:
            numpy_env.__init__(env, plant)
        numpy_env.step(int(actions[i % 50]))

    env_us = plant_us = numpy_us = math.inf
    for _ in range(args.repeats):  # interleaved, best of: machine noise hits all three alike
        env_us = min(env_us, per_step_us(env_steps, n))
        plant_us = min(plant_us, per_step_us(plant_steps, n))
        numpy_us = min(numpy_us, per_step_us(numpy_steps, max(n // 20, 50)))
    env.close()
    plant.close()

    report = "\n".join(
        [
            "## Environment step (`python benchmarks/bench_env.py`)",
            "",
            "µs per control step (0.5 s, disturbance on, paper observation), best of "
            f"{args.repeats} interleaved runs. Targets: env.step ≤ 5× the plant hot path; "
            "≥ 8× faster than the numpy re-implementation.",
            "",
            "| env.step (FMU) | plant hot path | numpy re-implementation | env / plant "
            "| numpy / env |",
            "|---|---|---|---|---|",
            f"| {env_us:.1f} | {plant_us:.1f} | {numpy_us:.1f} | **{env_us / plant_us:.2f}×** "
            f"| **{numpy_us / env_us:.1f}×** |",
        ]
    )  # fmt: skip
    print(report)
    if not args.no_write:
        update_section("bench_env", report)


if __name__ == "__main__":
    main()
