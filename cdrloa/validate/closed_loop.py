"""A policy in the loop with the vessel FMU: onnxruntime (or the torch policy of a run, or the
exported C on the emulated target: ``validate.pil``) picks the actions, ``cdrloa.env.observation``
measures and stacks exactly as the training environment does (Gauss–Seidel at every
communication point: plant state -> sensors -> policy -> plant doStep), and
``cdrloa.plant.vessel.Plant`` integrates.

Timing is the environment's own implementation, ``cdrloa.plant.timing.LoopTiming``, one per
lane: a command acts ``actuation_delay`` s after its control instant (the plant step split
where it takes effect), the pose sensors see the vessel ``sensor_latency`` s late while u, v, r
are current; the sensors are measured on the sensed state, the outcome (collision, goal) on the
true one, at the control instants. With both 0 the plant takes one step per interval.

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
from typing import Protocol

import numpy as np

from ..cosim.trace import EpisodeTrace
from ..plant.timing import LoopTiming, check_delay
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
    actuation_delay: float = 0.0  # s from a control instant until its command acts
    sensor_latency: float = 0.0  # s by which the pose sensors lag the vessel
    seed: int = 0  # of the start and sensor noise streams

    def __post_init__(self) -> None:
        if not (math.isfinite(self.disturbance_gain) and 0.0 <= self.disturbance_gain <= 100.0):
            raise ValueError(f"disturbance gain {self.disturbance_gain} must be in [0, 100]")
        if self.sensor_noise < 0 or min(self.start_noise) < 0:
            raise ValueError("noise levels must be >= 0")
        # LoopTiming's own check: a number of seconds in [0, MAX_DELAY]
        object.__setattr__(
            self, "actuation_delay", check_delay("actuation_delay", self.actuation_delay)
        )
        object.__setattr__(
            self, "sensor_latency", check_delay("sensor_latency", self.sensor_latency)
        )

    @property
    def timed(self) -> bool:
        """Whether the loop has an actuation delay or a sensor latency."""
        return bool(self.actuation_delay or self.sensor_latency)

    def describe(self) -> str:
        parts = [f"disturbance gain {self.disturbance_gain:g}"]
        if any(self.start_noise):
            parts.append("start noise σ = ({:g} m, {:g} m, {:g} rad)".format(*self.start_noise))
        if self.sensor_noise:
            parts.append(f"sensor noise ×{self.sensor_noise:g}")
        if self.actuation_delay:
            parts.append(f"actuation delay {self.actuation_delay:g} s")
        if self.sensor_latency:
            parts.append(f"sensor latency {self.sensor_latency:g} s")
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


class SensorController(Protocol):
    """A controller that takes the raw sensors and integrates the commands itself (the exported
    C on a target: ``validate.pil``), ``n`` lanes at once."""

    def start(self, n: int) -> None:
        """Lanes 0..n-1 begin an episode (empty history, commands 0) at their next step."""

    def step(self, sensors: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One control step of every lane: (n, sensors) -> actions (n,), commands (n, 2) in
        force after the step, instructions (n,) the step took on the target."""


class PolicyLoop:
    """Closed loops of one policy with ``batch_size`` vessel plants stepped in lockstep.

    ``policy`` maps the stacked observations of all lanes to their actions (the frames and the
    thrust integration are ``LaneBatch``'s); or ``controller``, a ``SensorController``, takes
    the raw sensors and returns the commands itself (``policy`` is then None)."""

    def __init__(
        self,
        policy: BatchPolicy | None,
        metadata: PolicyMetadata,
        fmu_path: str | Path | None = None,
        *,
        batch_size: int = 128,
        steps: int = DEFAULT_STEPS,
        controller: SensorController | None = None,
    ):
        if batch_size < 1 or steps < 1:
            raise ValueError(f"batch_size = {batch_size} and steps = {steps} must be >= 1")
        if (policy is None) == (controller is None):
            raise ValueError("give a policy or a controller, not both")
        self.policy, self.metadata, self.steps = policy, metadata, steps
        self.controller = controller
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
        instructions = np.zeros((n, steps), np.int64) if self.controller is not None else None
        noise = [np.random.default_rng([conditions.seed, first + i, 1]) for i in range(n)]
        gain = {"disturbance_gain": conditions.disturbance_gain}
        timings = None
        if conditions.timed:
            interval = self.metadata.control_interval
            delay, latency = conditions.actuation_delay, conditions.sensor_latency
            timings = [LoopTiming(interval, delay, latency) for _ in range(n)]
        for i, (plant, s) in enumerate(zip(plants, scenarios, strict=True)):
            x, y, psi = s.start
            states[i, 0] = plant.reset(initial_state={"x": x, "y": y, "psi": psi}, parameters=gain)
            if timings is not None:
                timings[i].reset(states[i, 0])
        if self.controller is not None:
            self.controller.start(n)
        sensors = self._sensors(lanes, states[:, 0], None, outcome[:, 0], conditions, noise)
        for t in range(steps):
            if self.controller is not None:
                acted, commanded, instructions[:, t] = self.controller.step(sensors)
                actions[:, t] = acted
            else:
                actions[:, t] = np.asarray(self.policy(lanes.observe(sensors)), dtype=np.int64)
                commanded = lanes.act(actions[:, t])
            sensed = self._advance(plants, timings, commanded, taus[:, t], states[:, t + 1])
            sensors = self._sensors(
                lanes, states[:, t + 1], sensed, outcome[:, t + 1], conditions, noise
            )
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
                instructions=None if instructions is None else instructions[i],
            )
            for i in range(n)
        ]

    def _sensors(self, lanes, states, sensed, outcome, conditions: Conditions, noise) -> np.ndarray:
        """The sensors of the ``sensed`` states (None: the true ``states``, no latency) with
        their noise; the outcome of the true ``states`` into ``outcome``."""
        sensors, outcome[:] = lanes.measure(states)
        if sensed is not None:
            sensors, _ = lanes.measure(sensed)
        if conditions.sensor_noise:
            std = conditions.sensor_noise * self._noise_std
            pairs = zip(sensors, noise, strict=True)
            sensors = np.stack([s + rng.normal(0.0, std) for s, rng in pairs])
        return sensors

    @staticmethod
    def _advance(plants, timings, commanded: np.ndarray, taus: np.ndarray, out: np.ndarray):
        """Issues each lane's command and steps its plant to the next control instant (through
        its ``LoopTiming`` when there is one); ``taus`` gets the command acting at the start of
        the interval, ``out`` the true states. Returns the sensed states (None: the true ones)."""
        # One thread: on this 2-vCPU machine two threads stepping half the lanes each measured
        # no faster, and two processes only 1.3-1.6x for the plant alone (bench_validate.py).
        if timings is None:
            for i, plant in enumerate(plants):
                out[i] = plant.step(commanded[i, 0], commanded[i, 1])
            taus[:] = commanded
            return None
        sensed = np.empty_like(out)
        latency = timings[0].sensor_latency > 0.0
        for i, (plant, timing) in enumerate(zip(plants, timings, strict=True)):
            tau_u, tau_r = float(commanded[i, 0]), float(commanded[i, 1])
            taus[i] = acting_at_start(timing, (tau_u, tau_r))
            out[i], sensed[i] = timing.step(plant, tau_u, tau_r)
        return sensed if latency else None

    def close(self) -> None:
        for plant in self._plants:
            plant.close()
        self._plants = []

    def __enter__(self) -> PolicyLoop:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def acting_at_start(timing: LoopTiming, command: tuple[float, float]) -> tuple[float, float]:
    """The command that acts at the start of the interval when ``command`` is issued now (call
    before ``timing.step``): the new one without delay, else the pending one due now, else
    the one in force. For a delay of whole intervals it is the command over the whole
    interval (0.5 s: the previous one)."""
    if timing.actuation_delay == 0.0:
        return command
    for wait, tau_u, tau_r in timing.pending():
        if wait <= 1e-9 * timing.interval:
            return (tau_u, tau_r)
    return timing.in_force
