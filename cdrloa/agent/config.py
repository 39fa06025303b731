"""``DQNConfig``, the DQN's hyperparameters, apart from the agent: importing it needs no torch,
so the CLI, the run configuration (``cdrloa.training.config``) and the torch-free validator can
read and check configs without the second it takes to import torch. ``cdrloa.agent.dqn``
re-exports it."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal


@dataclass
class DQNConfig:
    """Hyperparameters. Defaults are set for 50-step episodes and a budget of a few hundred
    episodes (the paper reports solving the undisturbed task within 300 episodes)."""

    lr: float = 5e-4  # Adam
    # lr falls linearly to lr_end over the first lr_decay_steps env steps, then stays there;
    # None keeps lr constant (the default and the paper's)
    lr_end: float | None = None
    lr_decay_steps: int = 1_000_000
    gamma: float = 0.99  # horizon ~100 steps > T_c = 50, so the goal stays visible from step 1
    batch_size: int = 64
    buffer_size: int = 50_000  # 1000 episodes: all of a typical run, so nothing is forgotten
    learning_starts: int = 500  # env steps (10 episodes) of random-ish data before updating
    train_freq: int = 1  # env steps between update rounds
    gradient_steps: int = 1  # updates per round
    target_update: Literal["hard", "polyak"] = "hard"
    target_update_interval: int = 50  # "hard": copy every C updates (paper: C = 50)
    tau: float = 0.005  # "polyak": theta- <- tau * theta + (1 - tau) * theta- after every update
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_decay: int = 10_000  # linear decay length, in `eps_decay_unit`s (200 episodes of 50 steps)
    eps_decay_unit: Literal["steps", "episodes"] = "steps"
    reward_scale: float = 1.0  # stored reward = scale * reward; Q in scaled units, same argmax
    # share of exploratory actions taken from the ``guide`` policy passed to ``learn`` instead of
    # uniformly at random: exploration that actually leaves the start area
    guide_fraction: float = 0.0
    # "zeta": temporally-extended epsilon-greedy (Dabney et al. 2021, "ez-greedy"): an
    # exploratory random action is held for n ~ Zipf(repeat_exponent) steps (at most
    # repeat_max), so the integrated thrust actually builds up instead of random-walking
    # around 0 N; "none": the paper's one-step epsilon-greedy. Needs no privileged guide.
    explore_repeat: Literal["none", "zeta"] = "none"
    repeat_exponent: float = 2.0
    repeat_max: int = 20
    # count-based exploration bonus (cdrloa.agent.novelty): beta / sqrt(visits) added to the
    # learner's reward for the cell of the newest frame's features ``novelty_features`` (indices
    # into the frame, e.g. the paper observation's x, y = 4, 5) on a grid of ``novelty_cell``
    novelty_bonus: float = 0.0
    novelty_features: tuple[int, ...] = ()
    novelty_cell: float = 1.0
    huber: bool = True  # smooth L1 (delta = 1) instead of the paper's squared error, eq. 34
    max_grad_norm: float | None = 10.0
    double_dqn: bool = True
    dueling: bool = True
    n_step: int = 3  # 3-step returns: faster credit assignment over 50 steps, little bias
    # proportional prioritised replay (cdrloa.agent.prioritized): windows drawn with
    # probability ~ (|TD error| + eps)**priority_alpha, losses weighted by (N P)**-beta, beta
    # rising linearly from priority_beta to 1 over priority_beta_steps env steps
    prioritized_replay: bool = False
    priority_alpha: float = 0.6
    priority_beta: float = 0.4
    priority_beta_steps: int = 1_000_000
    conv_channels: tuple[int, ...] = (32, 64)
    kernel_sizes: tuple[int, ...] = (2, 2)
    hidden: int = 128
    # the policy that is evaluated, kept and saved: an exponential moving average of the online
    # network's weights, theta_bar <- (1 - a) theta_bar + a theta after every update (a =
    # policy_average; ~1 / a updates of memory), while exploration acts with the online network;
    # None: the online network itself (the default and the paper's)
    policy_average: float | None = None
    # train on each sampled transition or, with probability 1/2, on its port-starboard mirror
    # image (cdrloa.env.mirror): twice the situations from the same experience. Needs the
    # observation's mirror map (relative observations); False: the paper's plain replay
    mirror_augment: bool = False
    # the network is port-starboard symmetric by construction (QNetwork's mirror): needs the
    # same mirror map as mirror_augment
    mirror_symmetric: bool = False
    seed: int = 0
    torch_deterministic: bool = True

    def __post_init__(self) -> None:
        self.conv_channels = tuple(int(c) for c in self.conv_channels)
        self.kernel_sizes = tuple(int(k) for k in self.kernel_sizes)
        self.novelty_features = tuple(int(i) for i in self.novelty_features)
        finite = math.isfinite
        checks = {
            "lr": lambda: self.lr > 0 and finite(self.lr),
            "lr_end": lambda: self.lr_end is None or (self.lr_end > 0 and finite(self.lr_end)),
            "lr_decay_steps": lambda: self.lr_decay_steps >= 1,
            "reward_scale": lambda: self.reward_scale > 0 and finite(self.reward_scale),
            "guide_fraction": lambda: 0.0 <= self.guide_fraction <= 1.0,
            "explore_repeat": lambda: self.explore_repeat in ("none", "zeta"),
            "repeat_exponent": lambda: self.repeat_exponent > 1 and finite(self.repeat_exponent),
            "repeat_max": lambda: self.repeat_max >= 1,
            "novelty_bonus": lambda: self.novelty_bonus >= 0 and finite(self.novelty_bonus),
            "novelty_cell": lambda: self.novelty_cell > 0 and finite(self.novelty_cell),
            "novelty_features": lambda: (
                (self.novelty_bonus == 0)
                or (len(self.novelty_features) > 0 and min(self.novelty_features) >= 0)
            ),
            "gamma": lambda: 0.0 <= self.gamma <= 1.0,
            "batch_size": lambda: self.batch_size >= 1,
            "buffer_size": lambda: self.buffer_size >= 1,
            "learning_starts": lambda: self.learning_starts >= 0,
            "train_freq": lambda: self.train_freq >= 1,
            "gradient_steps": lambda: self.gradient_steps >= 1,
            "target_update": lambda: self.target_update in ("hard", "polyak"),
            "target_update_interval": lambda: self.target_update_interval >= 1,
            "tau": lambda: 0.0 < self.tau <= 1.0,
            "eps_start": lambda: 0.0 <= self.eps_start <= 1.0,
            "eps_end": lambda: 0.0 <= self.eps_end <= 1.0,
            "eps_decay": lambda: self.eps_decay >= 0 and finite(self.eps_decay),
            "eps_decay_unit": lambda: self.eps_decay_unit in ("steps", "episodes"),
            # None or inf: no clipping (the gradient is still checked for NaN/inf)
            "max_grad_norm": lambda: self.max_grad_norm is None or self.max_grad_norm > 0,
            "n_step": lambda: self.n_step >= 1,
            "prioritized_replay": lambda: isinstance(self.prioritized_replay, bool),
            "priority_alpha": lambda: self.priority_alpha >= 0 and finite(self.priority_alpha),
            "priority_beta": lambda: 0.0 <= self.priority_beta <= 1.0,
            "priority_beta_steps": lambda: self.priority_beta_steps >= 1,
            "hidden": lambda: self.hidden >= 1,
            "mirror_augment": lambda: isinstance(self.mirror_augment, bool),
            "mirror_symmetric": lambda: isinstance(self.mirror_symmetric, bool),
            "policy_average": lambda: (
                self.policy_average is None or (0.0 < self.policy_average <= 1.0)
            ),
        }
        for name, check in checks.items():
            try:
                ok = bool(check())
            except TypeError:  # e.g. a string from a config file
                ok = False
            if not ok:
                raise ValueError(f"DQNConfig.{name} has invalid value {getattr(self, name)!r}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DQNConfig:
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown DQNConfig field(s): {sorted(unknown)}")
        return cls(**d)
