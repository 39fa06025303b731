"""DQN agent of CDRLOA: CNN data-fusion Q-network, replay buffer, Algorithm 1 training loop.

``DQNConfig`` (torch-free, ``cdrloa.agent.config``) is imported with the package; the rest
imports torch and loads on first use, so reading a config does not pay for torch."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from .config import DQNConfig

if TYPE_CHECKING:
    from ..util.threads import configure_torch_threads
    from .dqn import DQN, EpisodeStats, td_target
    from .network import QNetwork
    from .replay import ReplayBuffer, ReplaySample

_LAZY = {
    "DQN": "dqn",
    "EpisodeStats": "dqn",
    "td_target": "dqn",
    "QNetwork": "network",
    "ReplayBuffer": "replay",
    "ReplaySample": "replay",
    "configure_torch_threads": "..util.threads",  # the agent's thread count, set per process
}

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


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    module = module if module.startswith(".") else f".{module}"
    value = getattr(importlib.import_module(module, __name__), name)
    globals()[name] = value  # later lookups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
