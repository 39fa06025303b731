"""The settings of the teacher-student method (``method = "distill"`` in a run config): the
``[distill]`` table (DAgger from the privileged teacher) and the ``[finetune]`` table (PPO on
the env's reward, anchored to the distilled policy). Torch-free, like the rest of the config."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from ..util import checks

TEACHERS = ("privileged_mpc",)


@dataclass(frozen=True)
class DistillSettings:
    """DAgger (Ross et al. 2011): roll out, label every visited state with the teacher's action
    scores, aggregate, refit the student on all of it.

    Iteration 0 rolls out ``first_episodes`` with the teacher acting; iteration i rolls out
    ``episodes`` in which each step is the teacher's with probability ``teacher_share[i]`` (the
    last entry repeats), else the student's greedy action. The student is fitted to soft
    targets softmax(-scores / ``temperature``) (scores in the teacher's units, about metres), so
    near-equal actions share the target, for ``epochs`` passes over the aggregate.

    ``critical_weight`` k weighs each state's loss by 1 + k x min(spread, 10), the spread being
    the teacher's worst kept score minus its best: states where the wrong action costs much
    (beside an obstacle) count more than open water, where every action scores alike
    (cost-sensitive imitation, as AggreVaTe weighs by cost-to-go; Ross and Bagnell 2014)."""

    iterations: int = 12
    first_episodes: int = 600
    episodes: int = 400
    teacher_share: tuple[float, ...] = (1.0, 0.5, 0.3, 0.2, 0.1, 0.0)
    temperature: float = 0.1
    epochs: int = 15
    batch_size: int = 256
    lr: float = 1e-3
    lanes: int = 16
    teacher: str = "privileged_mpc"
    teacher_settings: dict[str, Any] = field(default_factory=dict)  # PrivilegedMPC keywords
    critical_weight: float = 0.0

    def __post_init__(self) -> None:
        # 0 iterations: no DAgger stage, for fine-tuning a given policy ([finetune].start_from)
        _set(self, "iterations", checks.integer("distill.iterations", self.iterations, minimum=0))
        for name in ("first_episodes", "episodes", "epochs", "batch_size", "lanes"):
            _set(self, name, checks.count(f"distill.{name}", getattr(self, name)))
        shares = self.teacher_share
        if isinstance(shares, str) or not isinstance(shares, list | tuple) or not shares:
            raise ValueError(f"distill.teacher_share = {shares!r} must be a list of numbers")
        shares = tuple(checks.number("distill.teacher_share", b) for b in shares)
        if not all(0.0 <= b <= 1.0 for b in shares):
            raise ValueError(f"distill.teacher_share = {list(shares)} must lie within [0, 1]")
        _set(self, "teacher_share", shares)
        _set(self, "temperature", checks.positive("distill.temperature", self.temperature))
        _set(self, "lr", checks.positive("distill.lr", self.lr))
        _set(
            self,
            "critical_weight",
            checks.non_negative("distill.critical_weight", self.critical_weight),
        )
        if self.teacher not in TEACHERS:
            raise ValueError(f"distill.teacher = {self.teacher!r} must be one of {TEACHERS}")
        if not isinstance(self.teacher_settings, dict):
            raise ValueError(
                f"distill.teacher_settings = {self.teacher_settings!r} must be a table"
            )

    def share(self, iteration: int) -> float:
        return self.teacher_share[min(iteration, len(self.teacher_share) - 1)]

    def rollouts(self, iteration: int) -> int:
        return self.first_episodes if iteration == 0 else self.episodes


@dataclass(frozen=True)
class FinetuneSettings:
    """PPO (Schulman et al. 2017) from the distilled student on the env's own reward. Each update
    flies one episode per lane with actions sampled from the policy, estimates advantages with
    GAE(``gamma``, ``gae_lambda``) against a separate value network, and takes ``epochs``
    passes of clipped (``clip``) policy-gradient steps in minibatches of ``minibatch``, plus
    ``kl_weight`` times the KL divergence from the distilled policy (so the policy improves on
    it without forgetting it). The first ``value_warmup`` updates fit the value network alone.
    Every ``eval_every`` updates the greedy policy is evaluated and the best one kept.

    ``start_from`` (a policy file, e.g. a run's ``policy.pt``, with the run's network and
    observation) fine-tunes that policy instead of a distilled one, and anchors the KL term to
    it; the DAgger stage is then skipped (``[distill].iterations = 0``).

    ``privileged_value`` tells the value network (never the policy) each episode's drawn
    actuation delay, sensor latency and disturbance gain."""

    updates: int = 1000
    lanes: int = 64
    lr: float = 5e-5
    value_lr: float = 5e-4
    gamma: float = 0.97
    gae_lambda: float = 0.95
    clip: float = 0.1
    epochs: int = 4
    minibatch: int = 512
    kl_weight: float = 0.05
    entropy: float = 0.0
    value_warmup: int = 20
    max_grad_norm: float = 1.0
    eval_every: int = 25
    start_from: str = ""  # a policy file to fine-tune, relative to where training runs
    privileged_value: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.privileged_value, bool):
            raise ValueError(
                f"finetune.privileged_value = {self.privileged_value!r} must be true or false"
            )
        if not isinstance(self.start_from, str):
            raise ValueError(f"finetune.start_from = {self.start_from!r} must be a file path")
        for name in ("lanes", "epochs", "minibatch", "eval_every"):
            _set(self, name, checks.count(f"finetune.{name}", getattr(self, name)))
        for name in ("updates", "value_warmup"):
            _set(self, name, checks.integer(f"finetune.{name}", getattr(self, name), minimum=0))
        for name in ("lr", "value_lr", "clip", "max_grad_norm"):
            _set(self, name, checks.positive(f"finetune.{name}", getattr(self, name)))
        for name in ("kl_weight", "entropy"):
            _set(self, name, checks.non_negative(f"finetune.{name}", getattr(self, name)))
        for name in ("gamma", "gae_lambda"):
            value = checks.number(f"finetune.{name}", getattr(self, name))
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"finetune.{name} = {value!r} must lie within [0, 1]")
            _set(self, name, value)


def settings_from(cls, table: dict[str, Any], name: str):
    """``cls`` from a config table; unknown keys and bad values name the table and key."""
    if not isinstance(table, dict):
        raise ValueError(f"{name} = {table!r} must be a table ([{name}] in TOML)")
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - known)
    if unknown:
        raise ValueError(f"unknown {name} keys {unknown}; allowed: {sorted(known)}")
    return cls(**table)


def as_table(settings) -> dict[str, Any]:
    """The settings (a dataclass: ``[distill]``, ``[finetune]`` or ``DQNConfig`` for
    ``[agent]``) as their TOML table (tuples as lists), every default written out but an unset
    ``start_from``, ``privileged_value``, ``critical_weight`` or ``mirror_symmetric`` (so run
    folders written before they existed keep their config and still resume)."""
    return {
        k: list(v) if isinstance(v, tuple) else v
        for k, v in dataclasses.asdict(settings).items()
        if not (k in _OMITTED_WHEN_UNSET and not v)
    }


_OMITTED_WHEN_UNSET = ("start_from", "privileged_value", "critical_weight", "mirror_symmetric")


def _set(obj, name: str, value) -> None:
    object.__setattr__(obj, name, value)
