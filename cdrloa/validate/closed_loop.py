"""A policy in the loop with the vessel FMU: onnxruntime (or the torch policy of a run) picks
the actions, ``cdrloa.env.observation`` measures and stacks exactly as the training environment
does (Gauss–Seidel at every communication point: plant state -> sensors -> policy -> plant
doStep), and ``cdrloa.plant.vessel.Plant`` integrates.

Episodes run in lockstep batches: every lane has its own plant instance (instantiated once,
reset per episode), the observation of all lanes is computed at once (``lanes.LaneBatch``), and
one batched policy call per control step serves all lanes. A batch of one is the plain
one-episode-at-a-time loop.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..cosim.trace import EpisodeTrace
from ..plant.vessel import Plant
from ..policy.metadata import PolicyMetadata
from ..world.scenario import Scenario, ScenarioError
from .lanes import LaneBatch

BatchPolicy = Callable[[np.ndarray], np.ndarray]  # (B, frames, features) float32 -> (B,) ints
DEFAULT_STEPS = 50  # T_c: the paper's control sequence length
# Standard deviation of each sensor's Gaussian noise at sensor_noise = 1 (sigma, a binary flag,
# stays exact)
SENSOR_NOISE_STD = {
    "sigma": 0.0,
    "u": 0.02,
    "v": 0.02,
    "r": 0.02,
    "x": 0.05,
    "y": 0.05,
    "psi": 0.02,
    "goal_distance": 0.05,
    "goal_bearing": 0.02,
}
RANGE_NOISE_STD = 0.05  # every range_k [m]
START_RETRIES = 100


@dataclass(frozen=True)
class Conditions:
    """What a validation episode runs under, beyond the scenario."""

    disturbance_gain: float = 0.0
    start_noise: tuple[float, float, float] = (0.0, 0.0, 0.0)  # std of start x, y [m], psi
    sensor_noise: float = 0.0  # multiple of SENSOR_NOISE_STD
    action_delay: int = 0  # control samples between a decision and its actuation
    seed: int = 0  # of the start and sensor noise streams

    def __post_init__(self) -> None:
        if not (math.isfinite(self.disturbance_gain) and 0.0 <= self.disturbance_gain <= 100.0):
            raise ValueError(f"disturbance gain {self.disturbance_gain} must be in [0, 100]")
        if self.sensor_noise < 0 or min(self.start_noise) < 0 or self.action_delay not in (0, 1):
            raise ValueError("noise levels must be >= 0 and action_delay 0 or 1")

    def describe(self) -> str:
        parts = [f"disturbance gain {self.disturbance_gain:g}"]
        if any(self.start_noise):
            parts.append("start noise σ = ({:g} m, {:g} m, {:g} rad)".format(*self.start_noise))
        if self.sensor_noise:
            parts.append(f"sensor noise ×{self.sensor_noise:g}")
        if self.action_delay:
            parts.append(f"{self.action_delay}-sample actuation delay")
        return ", ".join(parts)


def perturbed_start(scenario: Scenario, conditions: Conditions, index: int) -> Scenario:
    """The scenario with its start pose drawn around the nominal one (redrawn while it would
    start inside or too near an obstacle)."""
    if not any(conditions.start_noise):
        return scenario
    rng = np.random.default_rng([conditions.seed, index, 0])
    for _ in range(START_RETRIES):
        start = np.asarray(scenario.start) + rng.normal(0.0, conditions.start_noise)
        try:
            return replace(scenario, start=tuple(float(s) for s in start))
        except ScenarioError:
            continue
    raise ScenarioError(f"{scenario.name}: no valid perturbed start in {START_RETRIES} draws")


def sensor_noise_std(metadata: PolicyMetadata) -> np.ndarray:
    return np.array(
        [
            RANGE_NOISE_STD if n.startswith("range_") else SENSOR_NOISE_STD[n]
            for n in metadata.sensors
        ]
    )


class PolicyLoop:
    """Closed loops of one policy with ``batch_size`` vessel plants stepped in lockstep."""

    def __init__(
        self,
        policy: BatchPolicy,
        metadata: PolicyMetadata,
        fmu_path: str | Path | None = None,
        *,
        batch_size: int = 128,
        steps: int = DEFAULT_STEPS,
    ):
        if batch_size < 1 or steps < 1:
            raise ValueError(f"batch_size = {batch_size} and steps = {steps} must be >= 1")
        self.policy, self.metadata, self.steps = policy, metadata, steps
        self.config = metadata.observation_config()
        self.fmu_path = fmu_path
        self.batch_size = batch_size
        self._plants: list[Plant] = []
        self._noise_std = sensor_noise_std(metadata)

    def _plant(self, lane: int) -> Plant:
        while len(self._plants) <= lane:
            plant = Plant(
                self.fmu_path,
                step_size=self.metadata.control_interval,
                instance_name=f"lane{len(self._plants)}",
            )
            self._plants.append(plant)
        return self._plants[lane]

    def run(
        self,
        scenarios: Sequence[Scenario],
        conditions: Conditions = Conditions(),
        progress: Callable[[int], None] | None = None,
        *,
        offset: int = 0,
    ) -> list[EpisodeTrace]:
        """One trace per scenario. ``offset``: the index of ``scenarios[0]`` in its run, which
        seeds the start and sensor noise of each episode (a chunk of a run gives exactly the
        episodes of the whole run; to batch them alike too, start chunks at multiples of
        ``batch_size``)."""
        traces: list[EpisodeTrace] = []
        for first in range(0, len(scenarios), self.batch_size):
            batch = scenarios[first : first + self.batch_size]
            traces += self._run_batch(batch, conditions, offset + first)
            if progress is not None:
                progress(len(batch))
        return traces

    def _run_batch(self, scenarios, conditions: Conditions, first: int) -> list[EpisodeTrace]:
        n, steps = len(scenarios), self.steps
        scenarios = [perturbed_start(s, conditions, first + i) for i, s in enumerate(scenarios)]
        lanes = LaneBatch(self.config, scenarios)
        plants = [self._plant(i) for i in range(n)]
        states = np.zeros((n, steps + 1, 6))
        actions = np.zeros((n, steps), np.int64)
        taus = np.zeros((n, steps, 2))
        outcome = np.zeros((n, steps + 1, 4))  # collided, reached, min_clearance, distance
        noise = [np.random.default_rng([conditions.seed, first + i, 1]) for i in range(n)]
        gain = {"disturbance_gain": conditions.disturbance_gain}
        for i, (plant, s) in enumerate(zip(plants, scenarios, strict=True)):
            x, y, psi = s.start
            states[i, 0] = plant.reset(initial_state={"x": x, "y": y, "psi": psi}, parameters=gain)
        pending = np.zeros((n, 2))  # what a delayed actuator applies next
        obs = lanes.observe(self._sensors(lanes, states[:, 0], outcome[:, 0], conditions, noise))
        for t in range(steps):
            actions[:, t] = np.asarray(self.policy(obs), dtype=np.int64)
            commanded = lanes.act(actions[:, t])
            if conditions.action_delay:
                taus[:, t], pending = pending, commanded
            else:
                taus[:, t] = commanded
            self._step_plants(plants, taus[:, t], states[:, t + 1])
            sensors = self._sensors(lanes, states[:, t + 1], outcome[:, t + 1], conditions, noise)
            obs = lanes.observe(sensors)
        return [
            EpisodeTrace(
                states=states[i],
                actions=actions[i],
                taus=taus[i],
                collided=outcome[i, :, 0] > 0,
                reached=outcome[i, :, 1] > 0,
                min_clearance=outcome[i, :, 2],
                distance_to_goal=outcome[i, :, 3],
                order="gauss-seidel",
            )
            for i in range(n)
        ]

    def _sensors(self, lanes, states, outcome, conditions: Conditions, noise) -> np.ndarray:
        sensors, outcome[:] = lanes.measure(states)
        if conditions.sensor_noise:
            std = conditions.sensor_noise * self._noise_std
            pairs = zip(sensors, noise, strict=True)
            sensors = np.stack([s + rng.normal(0.0, std) for s, rng in pairs])
        return sensors

    @staticmethod
    def _step_plants(plants, taus: np.ndarray, out: np.ndarray) -> None:
        # One thread: on this 2-vCPU machine two threads stepping half the lanes each measured
        # no faster, and two processes only 1.3-1.6x for the plant alone (bench_validate.py).
        for i, plant in enumerate(plants):
            out[i] = plant.step(taus[i, 0], taus[i, 1])

    def close(self) -> None:
        for plant in self._plants:
            plant.close()
        self._plants = []

    def __enter__(self) -> PolicyLoop:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
