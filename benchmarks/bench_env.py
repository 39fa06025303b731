"""Environment step cost, side by side in one run.

1. ``cdrloa/VesselAvoid-v0`` ``env.step`` (FMU through cdrloa.plant, geometry and reward in Python);
2. the plant hot path alone (``Plant.step``) at the same control interval;
3. the same dynamics in numpy (``cdrloa.plant.model.VesselModel`` with the eq. 11
   disturbance, RK4 with the FMU's 0.01 s sub-step), as native-Python peers (gym-auv style)
   step their vessels in Python.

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
from cdrloa.plant import Plant
from cdrloa.plant.model import VesselModel, eq11_disturbance

sys.path.insert(0, str(Path(__file__).parent))
from report import update_section  # noqa: E402


class NumpyVessel:
    """The vessel in numpy (``cdrloa.plant.model.VesselModel``, the FMU's equations and its
    eq. 11 disturbance), stepped as the FMU steps: RK4 in equal 0.01 s sub-steps."""

    def __init__(self, plant: Plant, gain: float = 0.0):
        self.model, self.gain = VesselModel.from_plant(plant), gain
        self.state, self.t = (0.0,) * 6, 0.0

    def disturbance(self, t: float) -> tuple[float, float, float]:
        surge, sway, yaw = eq11_disturbance(t)
        return (self.gain * surge, self.gain * sway, self.gain * yaw)

    def step(self, tau_u: float, tau_r: float, h: float) -> np.ndarray:
        force = self.disturbance if self.gain else (0.0, 0.0, 0.0)
        self.state = self.model.advance(self.state, tau_u, tau_r, h, disturbance=force, t=self.t)
        self.t += h
        return np.array(self.state)


class NumpyAvoidEnv:
    """The paper-mode step of VesselAvoid-v0 over NumpyVessel (same geometry and reward)."""

    def __init__(self, env, plant: Plant):
        self.ref = env.unwrapped
        self.vessel = NumpyVessel(plant, gain=self.ref.disturbance_gain)  # the FMU's coefficients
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
    )
    print(report)
    if not args.no_write:
        update_section("bench_env", report)


if __name__ == "__main__":
    main()
