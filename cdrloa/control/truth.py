"""What a privileged controller may read of the running episode, which no sensor on the vessel
gives it: the true scenario (the map and the goal), the plant's true state and its clock, the
loop's timing (the delay line with the commands still pending) and the disturbance gain.

A controller that takes a ``Truth`` says so by taking it: the observation-only controllers
(``ModelPredictiveController``, ``RuleBasedController`` in relative mode) take none. Each field
is a function, called when the controller decides, so the accessor follows the episode as the
env resets and steps; ``Truth.of_env(env)`` reads a ``VesselAvoidEnv``."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..plant.timing import LoopTiming
from ..world.scenario import Scenario


@dataclass(frozen=True)
class Truth:
    scenario: Callable[[], Scenario | None]  # the episode's scenario (None before a reset)
    state: Callable[[], np.ndarray]  # the plant's state (x, y, psi, u, v, r)
    time: Callable[[], float]  # the plant's clock [s]; a reset sets it back to 0
    timing: Callable[[], LoopTiming | None] = lambda: None  # the episode's delay line
    disturbance_gain: Callable[[], float] = lambda: 0.0  # of eq. (11) in this episode

    @classmethod
    def of_env(cls, env) -> Truth:
        """The truth of ``env`` (a ``VesselAvoidEnv``, wrapped or not)."""
        inner = env.unwrapped
        return cls(
            scenario=lambda: inner.scenario,
            state=lambda: inner.plant.state,
            time=lambda: inner.plant.time,
            timing=lambda: inner.timing,
            disturbance_gain=lambda: inner.disturbance_gain,
        )


def observation_config(observation, controller: str):
    """``observation`` if it is an ``ObservationConfig``, else a TypeError that says how to build
    ``controller`` for an env."""
    from ..env.observation import ObservationConfig

    if not isinstance(observation, ObservationConfig):
        raise TypeError(
            f"{controller} takes the observation's ObservationConfig, not {observation!r}; for "
            f"an env use {controller}.from_env(env)"
        )
    return observation
