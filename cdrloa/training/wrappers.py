"""The wrappers of the training env: what a run adds to ``VesselAvoidEnv`` per episode.

- ``EpisodeRecorder`` accumulates what the metrics need over each episode (the agent only sees
  the last step);
- ``Curriculum`` resets on the layouts of the episode's curriculum level
  (``TrainConfig.curriculum_episodes``, ``cdrloa.world.curriculum``);
- ``StartNoise`` trains from perturbed starts (``TrainConfig.start_noise``): each training
  episode of a fixed scenario starts uniformly within +-position m (x, y) and +-heading rad
  (psi) of the scenario's start, drawn from the env's ``np_random``, which the episode's reset
  seed sets, so a resumed run draws the same starts.

Why start noise: a policy trained from one start learns one route and may fail 0.3 m beside it
(before this, 9 of the 30 policies of the section-5 reproduction succeeded from fewer than 80 %
of 20 held-out starts within +-0.3 m, +-0.2 rad; README "Reproduction"). The evaluation, the
policy selection and every test episode start as their scenario says."""

from __future__ import annotations

import gymnasium as gym

from ..world.curriculum import layout_generator
from ..world.layouts import resolve_scenario
from ..world.scenario import Scenario, perturbed_start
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
        return perturbed_start(self.scenario, rng, self.position, self.heading, self.scenario.name)

    def reset(self, *, seed=None, options=None):
        options = {"scenario": self._draw, **(options or {})}
        return self.env.reset(seed=seed, options=options)


class EpisodeRecorder(gym.Wrapper):
    """Accumulates what the metrics need over each episode (the agent only sees the last step)."""

    def reset(self, **kwargs):
        self.reached = self.collided = False
        self.terms = dict.fromkeys(self.env.unwrapped.reward_fn.term_names, 0.0)
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.reached |= info["reached"]
        self.collided |= info["collided"]
        for k, v in info["reward_terms"].items():
            self.terms[k] += v
        self.last_info = info
        return obs, reward, terminated, truncated, info


class Curriculum(gym.Wrapper):
    """Resets its env on the layouts of the episode's level: ``first_episode / episodes`` and
    rising by ``1 / episodes`` per reset until it reaches 1."""

    def __init__(self, env: gym.Env, episodes: int, first_episode: int = 0):
        super().__init__(env)
        if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
            raise ValueError(f"curriculum episodes = {episodes!r} must be a positive integer")
        self.episodes, self.episode = episodes, first_episode

    @property
    def level(self) -> float:
        return min(1.0, self.episode / self.episodes)

    def reset(self, *, seed=None, options=None):
        options = {"scenario": layout_generator(self.level), **(options or {})}
        self.episode += 1
        return self.env.reset(seed=seed, options=options)
