"""DQN agent of CDRLOA: CNN data-fusion Q-network, replay buffer, Algorithm 1 training loop."""

from .dqn import DQN, DQNConfig, EpisodeStats, td_target
from .network import QNetwork
from .replay import ReplayBuffer, ReplaySample
from .runtime import configure_torch_threads

__all__ = [
    "DQN",
    "DQNConfig",
    "EpisodeStats",
    "QNetwork",
    "ReplayBuffer",
    "ReplaySample",
    "configure_torch_threads",
    "td_target",
]
