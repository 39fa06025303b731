"""Episodes of one env configuration flown side by side: ``EnvLanes`` holds ``n`` environments
and runs one whole episode per lane in lockstep, so a policy decides for every lane still
running in one batched call. The teacher-student trainer rolls out, labels and evaluates with
it; each lane is an ordinary ``VesselAvoidEnv`` (the FMU, the timing, the observation)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from .. import ENV_ID

# (observations of the lanes still running (m, frames, features), their lane indices (m,))
# -> their actions (m,)
BatchAct = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass
class Episode:
    """One lane's episode: what the trainer logs, and the per-step arrays it learns from."""

    seed: int
    info: dict[str, Any]  # the reset's info (conditions drawn)
    observations: list[np.ndarray] = field(default_factory=list)  # before each step
    actions: list[int] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    final_observation: np.ndarray | None = None
    terminated: bool = False
    reached: bool = False
    collided: bool = False

    @property
    def steps(self) -> int:
        return len(self.actions)

    @property
    def outcome(self) -> str:
        if self.collided:
            return "collision"
        return "success" if self.reached else "timeout"


class EnvLanes:
    """``n`` envs made from ``env_settings`` (``VesselAvoidEnv`` keyword arguments)."""

    def __init__(self, env_settings: dict[str, Any], n: int):
        self.envs: list[gym.Env] = []
        try:
            for _ in range(n):
                self.envs.append(gym.make(ENV_ID, **env_settings))
        except BaseException:
            self.close()
            raise

    def __len__(self) -> int:
        return len(self.envs)

    def run(
        self,
        seeds: Sequence[int],
        act: BatchAct,
        options: Sequence[dict[str, Any] | None] | None = None,
    ) -> list[Episode]:
        """One episode per seed (at most one per lane), reset with ``options[i]``; ``act``
        chooses the actions of the lanes still running at each step. An episode is judged
        as the env ends it: a success enters the goal disc without having collided."""
        if len(seeds) > len(self.envs):
            raise ValueError(f"{len(seeds)} episodes for {len(self.envs)} lanes")
        episodes, obs = [], []
        for i, seed in enumerate(seeds):
            o, info = self.envs[i].reset(seed=int(seed), options=options[i] if options else None)
            episodes.append(Episode(int(seed), info))
            obs.append(o)
        running = list(range(len(seeds)))
        while running:
            batch = np.stack([obs[i] for i in running])
            actions = np.asarray(act(batch, np.array(running)), dtype=np.int64)
            still = []
            for i, a in zip(running, actions, strict=True):
                episode = episodes[i]
                episode.observations.append(obs[i])
                episode.actions.append(int(a))
                o, reward, terminated, truncated, info = self.envs[i].step(int(a))
                episode.rewards.append(float(reward))
                episode.collided |= bool(info["collided"])
                episode.reached |= bool(info["reached"]) and not episode.collided
                obs[i] = o
                if terminated or truncated:
                    episode.final_observation, episode.terminated = o, bool(terminated)
                else:
                    still.append(i)
            running = still
        return episodes

    def run_all(
        self,
        seeds: Sequence[int],
        act: BatchAct,
        options: Sequence[dict[str, Any] | None] | None = None,
    ) -> list[Episode]:
        """``run`` over any number of seeds, one batch of the lanes at a time, in order."""
        n, episodes = len(self.envs), []
        for start in range(0, len(seeds), n):
            batch = slice(start, start + n)
            episodes += self.run(seeds[batch], act, None if options is None else options[batch])
        return episodes

    def close(self) -> None:
        for env in self.envs:
            env.close()
        self.envs = []
