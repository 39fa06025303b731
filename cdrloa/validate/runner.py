"""A validation: one controller over scenario sets and robustness families, with a verdict.

The *nominal* run (the given scenarios and disturbance) always comes first and is the one the
thresholds judge; the robustness families are reported each on its own:

- ``paper``: the paper's scenario;
- ``random``: held-out random layouts (``random:200`` unless the nominal set is random);
- ``disturbance``: the nominal scenarios at disturbance gains 0, 0.5, 1 and 2;
- ``start``: start pose perturbed with σ = (0.5 m, 0.5 m, 0.2 rad);
- ``noise``: Gaussian sensor noise at the documented standard deviations (×1);

(the two stochastic families repeat a small scenario set to at least ``STOCHASTIC_EPISODES``
episodes, each with its own draw);
- ``delay``: the nominal scenarios with an actuation delay of each of ``DELAYS`` s (0.5 s, one
  control interval, is the old "one-sample" delay);
- ``latency``: the nominal scenarios with a pose-sensor latency of each of ``LATENCIES`` s.

The delay and latency are ``cdrloa.plant.timing.LoopTiming``'s, as in the training
environment; a family's runs keep the nominal run's other timing (``--actuation-delay``,
``--sensor-latency``): the ``delay`` runs its latency, the ``latency`` runs its delay.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

from ..cosim.trace import EpisodeTrace
from ..world.scenario import Scenario, paper_scenario
from ..world.sets import DrawnSet, random_set
from .closed_loop import Conditions
from .metrics import EpisodeMetrics, aggregate, episode_metrics

FAMILIES = ("paper", "random", "disturbance", "start", "noise", "delay", "latency")
GAIN_SWEEP = (0.0, 0.5, 1.0, 2.0)
DELAYS = (0.25, 0.5, 1.0)  # s: half, one and two control intervals of 0.5 s
LATENCIES = (0.1, 0.25, 0.5)  # s
START_NOISE = (0.5, 0.5, 0.2)
HELD_OUT_RANDOM = 200
STOCHASTIC_EPISODES = 50

# runs one set of scenarios under some conditions -> one trace per scenario
Runner = Callable[[Sequence[Scenario], Conditions], list[EpisodeTrace]]


@dataclass
class RunResult:
    family: str
    label: str
    conditions: Conditions
    scenarios: list[Scenario]
    traces: list[EpisodeTrace]
    episodes: list[EpisodeMetrics]
    summary: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Thresholds:
    min_success: float | None = None
    max_collision: float | None = None

    def __post_init__(self) -> None:
        for name in ("min_success", "max_collision"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and 0.0 <= value <= 1.0):
                raise ValueError(f"--{name.replace('_', '-')} = {value} must be in [0, 1]")

    def failures(self, summary: dict) -> list[str]:
        out = []
        success, collision = summary["success"]["rate"], summary["collision"]["rate"]
        if self.min_success is not None and success < self.min_success:
            out.append(f"success {success:.3f} < --min-success {self.min_success:g}")
        if self.max_collision is not None and collision > self.max_collision:
            out.append(f"collision {collision:.3f} > --max-collision {self.max_collision:g}")
        return out


class FamilyError(ValueError):
    """A family the validator does not know; the message names it and lists the known ones."""


def check_families(families: Sequence[str]) -> None:
    unknown = sorted(set(families) - set(FAMILIES))
    if unknown:
        raise FamilyError(f"unknown families {unknown}; known: {', '.join(FAMILIES)}")


def plan(
    scenarios: Sequence[Scenario], base: Conditions, families: Sequence[str], *, lazy: bool = False
):
    """(family, label, scenarios, conditions) for every run, the nominal one first. ``lazy``:
    the held-out ``random`` family as a ``DrawnSet`` (drawn where it runs), else drawn now."""
    check_families(families)
    runs = [("nominal", "nominal", scenarios, base)]
    repeated = scenarios * max(1, math.ceil(STOCHASTIC_EPISODES / len(scenarios)))
    for family in (f for f in FAMILIES if f in families):
        if family == "paper":
            runs.append((family, "paper scenario", [paper_scenario()], base))
        elif family == "random":
            seed = base.seed + 1
            held_out = (
                DrawnSet("random", seed, range(HELD_OUT_RANDOM))
                if lazy
                else random_set(HELD_OUT_RANDOM, seed=seed)
            )
            runs.append((family, f"held-out random ×{HELD_OUT_RANDOM}", held_out, base))
        elif family == "disturbance":
            for gain in GAIN_SWEEP:
                runs.append(
                    (family, f"gain {gain:g}", scenarios, replace(base, disturbance_gain=gain))
                )
        elif family == "start":
            start = replace(base, start_noise=START_NOISE)
            runs.append((family, "perturbed start", repeated, start))
        elif family == "noise":
            runs.append((family, "sensor noise ×1", repeated, replace(base, sensor_noise=1.0)))
        elif family == "delay":
            for delay in DELAYS:
                timed = replace(base, actuation_delay=delay)
                runs.append((family, f"actuation delay {delay:g} s", scenarios, timed))
        elif family == "latency":
            for latency in LATENCIES:
                timed = replace(base, sensor_latency=latency)
                runs.append((family, f"sensor latency {latency:g} s", scenarios, timed))
    return runs


def measure_episodes(
    traces: Sequence[EpisodeTrace],
    scenarios: Sequence[Scenario],
    control_interval: float,
    *,
    until_goal: bool = False,
) -> list[EpisodeMetrics]:
    """Each trace's metrics, scenario by scenario (what a distributed validation's workers
    compute for their own chunks, so that the caller only merges)."""
    return [
        episode_metrics(t, s.name, control_interval, until_goal=until_goal)
        for t, s in zip(traces, scenarios, strict=True)
    ]


def run_result(run, traces: list[EpisodeTrace], episodes: list[EpisodeMetrics]) -> RunResult:
    """The ``RunResult`` of ``run`` (a ``plan`` entry) from its traces and their metrics."""
    family, label, scenarios, conditions = run
    return RunResult(
        family, label, conditions, list(scenarios), traces, episodes, aggregate(episodes)
    )


def validate_runs(
    runner: Runner, runs, control_interval: float, *, until_goal: bool = False
) -> list[RunResult]:
    results = []
    for run in runs:
        _, _, scenarios, conditions = run
        traces = runner(scenarios, conditions)
        episodes = measure_episodes(traces, scenarios, control_interval, until_goal=until_goal)
        results.append(run_result(run, traces, episodes))
    return results
