"""Training from perturbed starts (``TrainConfig.start_noise``): each training episode of a
fixed scenario starts uniformly within +-position m (x, y) and +-heading rad (psi) of the
scenario's start, drawn from the env's ``np_random``, which the episode's reset seed sets, so a
resumed run draws the same starts.

Why: a policy trained from one start learns one route and may fail 0.3 m beside it (before
this, 9 of the 30 policies of the section-5 reproduction succeeded from fewer than 80 % of 20
held-out starts within +-0.3 m, +-0.2 rad; README "Reproduction"). The evaluation, the policy
selection and every test episode start as their scenario says."""

from __future__ import annotations

import gymnasium as gym

from ..world.scenario import Scenario, perturbed_start, resolve_scenario
from .config import ConfigError, TrainConfig


def fixed_scenario(config: TrainConfig, key: str) -> Scenario:
    """The run's fixed scenario, whose start the setting ``key`` perturbs; a ``ConfigError``
    when the run draws a new scenario per episode."""
    base = resolve_scenario(config.env.get("scenario", "paper"))
    if not isinstance(base, Scenario):
        raise ConfigError(
            f"{key} perturbs the start of a fixed scenario; "
            f"scenario = {config.env.get('scenario')!r} draws a new one per episode"
        )
    return base


class StartNoise(gym.Wrapper):
    """Resets its env on ``scenario`` from a start perturbed by ``position``, ``heading``."""

    def __init__(self, env: gym.Env, scenario: Scenario, position: float, heading: float):
        super().__init__(env)
        self.scenario, self.position, self.heading = scenario, position, heading

    def _draw(self, rng) -> Scenario:
        return perturbed_start(self.scenario, rng, self.position, self.heading,
                               self.scenario.name)  # fmt: skip

    def reset(self, *, seed=None, options=None):
        options = {"scenario": self._draw, **(options or {})}
        return self.env.reset(seed=seed, options=options)
