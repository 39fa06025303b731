"""Training run configuration: typed, loaded from TOML, written back resolved next to results."""

from __future__ import annotations

import dataclasses
import math
import numbers
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from ..agent.config import DQNConfig  # torch-free: reading a config must not import torch

# The [env] table: VesselAvoidEnv's keyword arguments with their defaults (None: the env's own
# default is no value; tests/test_config.py checks this against the env's signature)
ENV_DEFAULTS: dict[str, Any] = {
    "scenario": "paper",  # paper, random, certified, cluttered, a scenario file, or a list
    "disturbance": False,  # eq. (11) off/on, a gain, or [low, high] drawn per episode
    "reward": "basic",  # "basic", "end_enhancement", "comprehensive" (the paper's) or "goal"
    "reward_weights": None,  # overrides of the reward's term weights, e.g. {obstacles = -40}
    "obs_mode": "paper",  # "paper" (absolute pose, sigma) or "relative" (goal and sonar beams)
    "control_interval": 0.5,  # s between control instants
    "max_steps": 50,  # control steps per episode (T_c)
    "history": 3,  # previous frames stacked with the current one (T_p)
    "sonar_range": 3.0,  # m (r_d)
    "n_beams": 16,  # sonar beams of the relative observation
    "delta_thrust": 5.0,  # N added to or taken from tau_u per step (Delta F_u)
    "rudder_moment": 5.0,  # N m, tau_r = +-F_r
    "thrust_range": (-10.0, 30.0),  # N, where tau_u saturates
    "end_speed_floor": 0.1,  # m/s, the end-enhancement term's speed floor
    "terminate_on_collision": False,  # end the episode at a collision
    "terminate_on_goal": False,  # end the episode at the goal
    "shaping_gamma": None,  # gamma_s of the goal reward's progress shaping (None: 1)
    "actuation_delay": 0.0,  # s from a control instant until its command acts, or [low, high]
    "sensor_latency": 0.0,  # s by which the pose sensors lag, or [low, high]
}
ENV_KEYS = tuple(ENV_DEFAULTS)
GUIDES = ("rule_based", "none")
METHODS = ("dqn", "distill")
# Settings of method "dqn" only: a "distill" run leaves them at their defaults and does not
# write them; of [agent] it takes only the network's shape.
DQN_ONLY = (
    "episodes",
    "guide",
    "eval_every",
    "reliable_window",
    "checkpoint_every",
    "selection_seeds",
    "selection_start_noise",
    "verification_starts",
    "start_noise",
    "curriculum_episodes",
    "selection_target",
    "extra_episodes",
)
NETWORK_KEYS = ("conv_channels", "kernel_sizes", "hidden", "dueling", "mirror_symmetric")
MAX_SEED = 2**63

# Engineered defaults (see README "Training"): rewards scaled so one step is O(0.5), a shorter
# horizon than 0.99, a rule-based controller choosing 80 % of the exploratory actions, a
# Polyak-averaged target (tau = 1/50: a smooth target that trails the network by ~50 updates,
# where the paper's copy every C = 50 trails by 0-50) and a shorter, lower epsilon schedule (the
# guide already makes early exploration useful). Against the earlier defaults (hard copies,
# eps_decay 5000, eps_end 0.05), median episodes to reliable success over 5 seeds went from 110
# to 90 calm and from 110 to 80 with disturbance (research/agent_defaults.py).
AGENT_DEFAULTS: dict[str, Any] = {
    "reward_scale": 0.03,
    "gamma": 0.95,
    "lr": 1e-3,
    "eps_decay": 3000,
    "eps_end": 0.02,
    "guide_fraction": 0.8,
    "target_update": "polyak",
    "tau": 0.02,
}


class ConfigError(ValueError):
    """A configuration value or key is invalid; the message names it."""


@dataclass
class TrainConfig:
    name: str = "paper"  # the run's name (its default output folder runs/NAME-seedS)
    episodes: int = 300  # training episodes of a "dqn" run
    seed: int = 0  # training seed: the learner's initialisation and its episodes' draws
    env: dict[str, Any] = field(default_factory=dict)  # VesselAvoidEnv keyword arguments
    agent: dict[str, Any] = field(default_factory=lambda: dict(AGENT_DEFAULTS))  # DQNConfig
    guide: str = "rule_based"  # exploration guide: "rule_based" or "none"
    eval_every: int = 10  # episodes between greedy evaluations
    eval_seeds: list[int] = field(default_factory=lambda: [0])  # one evaluation episode each
    success_threshold: float = 1.0  # success rate an evaluation needs to count as a success
    reliable_window: int = 4  # consecutive successful evaluations that make "reliable"
    checkpoint_every: int = 50  # episodes between checkpoints (and always at the end)
    # Policy selection: at every evaluation the greedy policy also runs one episode per
    # selection seed, and the best one (selection success, then mean return) becomes policy.pt
    # (the last weights stay in last_policy.pt). Empty: policy.pt is the last weights.
    selection_seeds: list[int] = field(default_factory=list)
    # Start perturbation of the selection episodes on a fixed scenario: uniform within
    # +-[0] m in x and y and +-[1] rad in psi (a random scenario is new per seed anyway).
    selection_start_noise: list[float] = field(default_factory=lambda: [0.0, 0.0])
    # Perturbed starts (a stream of their own) on which a policy is verified before it can be
    # kept: flown only when its evaluation succeeds and its selection episodes score as well as
    # the kept policy's, whose rate is then over selection + verification starts together. A
    # rate from 20 starts overrates the best of many policies; over 100 it overrates less. 0: none.
    verification_starts: int = 0
    # Start perturbation of the training episodes on a fixed scenario, likewise (drawn from
    # the episode's reset seed, so a resumed run draws the same starts). The evaluation and
    # the selection start as they say.
    start_noise: list[float] = field(default_factory=lambda: [0.0, 0.0])
    # Episodes over which random layouts grow from easy to full (cdrloa.world.curriculum); 0: none.
    curriculum_episodes: int = 0
    # Training past the budget until the kept policy is robust: while, after `episodes`, the
    # kept policy's selection success (with verification_starts: over both sets of starts) is
    # below `selection_target` (or its evaluation success below `success_threshold`), training
    # goes on, up to `extra_episodes` more, stopping at the first evaluation after which it is
    # not. 0: the run ends at `episodes`.
    selection_target: float = 0.0
    extra_episodes: int = 0
    # How the policy is learned: "dqn" (Algorithm 1; every setting above) or "distill" (DAgger
    # from a privileged teacher, then PPO fine-tuning: the [distill] and [finetune] tables,
    # evaluated on eval_seeds under every eval_conditions entry; cdrloa.training.student).
    method: str = "dqn"
    distill: dict[str, Any] = field(default_factory=dict)
    finetune: dict[str, Any] = field(default_factory=dict)
    # [actuation delay s, sensor latency s, disturbance gain] of each evaluation condition of a
    # "distill" run (empty: one, the env's defaults)
    eval_conditions: list[list[float]] = field(default_factory=list)

    def __post_init__(self) -> None:
        _check_name(self.name)
        self._check_method()
        for table in ("env", "agent"):
            value = getattr(self, table)
            if not isinstance(value, dict):
                raise ConfigError(f"{table} = {value!r} must be a table ([{table}] in TOML)")
        unknown = sorted(set(self.env) - set(ENV_KEYS))
        if unknown:
            raise ConfigError(f"unknown env keys {unknown}; allowed: {list(ENV_KEYS)}")
        weights = self.env.get("reward_weights")
        if weights is not None and not isinstance(weights, dict):
            raise ConfigError(
                f"env.reward_weights = {weights!r} must be a table of term = weight "
                "(reward_weights = { obstacles = -200.0 } in TOML)"
            )
        agent_fields = {f.name for f in dataclasses.fields(DQNConfig)} - {"seed"}
        unknown = sorted(set(self.agent) - agent_fields)
        if unknown:
            raise ConfigError(f"unknown agent keys {unknown}; allowed: {sorted(agent_fields)}")
        if self.guide not in GUIDES:
            raise ConfigError(f"guide = {self.guide!r} must be one of {GUIDES}")
        for key in ("episodes", "eval_every", "reliable_window", "checkpoint_every"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"{key} = {value!r} must be a positive integer")
        c = self.curriculum_episodes
        if isinstance(c, bool) or not isinstance(c, int) or c < 0:
            raise ConfigError(f"curriculum_episodes = {c!r} must be an integer >= 0")
        if c and self.env.get("scenario") != "random":
            raise ConfigError(
                f"curriculum_episodes = {c} grows random layouts; it needs env.scenario = "
                f"'random', not {self.env.get('scenario', 'paper')!r}"
            )
        for key in ("mirror_augment", "mirror_symmetric"):
            if self.agent.get(key) and self.env.get("obs_mode", "paper") != "relative":
                raise ConfigError(
                    f"agent.{key} = true mirrors relative observations; it needs "
                    f"env.obs_mode = 'relative', not {self.env.get('obs_mode', 'paper')!r}"
                )
        x = self.extra_episodes
        if isinstance(x, bool) or not isinstance(x, int) or x < 0:
            raise ConfigError(f"extra_episodes = {x!r} must be an integer >= 0")
        t = self.selection_target
        if isinstance(t, bool) or not isinstance(t, int | float) or not 0 <= t <= 1:
            raise ConfigError(f"selection_target = {t!r} must be a number in [0, 1]")
        if x and not (t and self.selection_seeds):
            raise ConfigError(
                f"extra_episodes = {x} trains on until the kept policy reaches "
                "selection_target on the selection_seeds: set both"
            )
        if (
            isinstance(self.seed, bool)
            or not isinstance(self.seed, int)
            or not 0 <= self.seed < MAX_SEED
        ):
            raise ConfigError(
                f"seed = {self.seed!r} must be a non-negative integer below 2**63 (torch's seed "
                "range, with room for the per-episode reset seeds seed + e)"
            )
        seeds = self.eval_seeds
        if (
            not isinstance(seeds, list | tuple)
            or not seeds
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds)
        ):
            raise ConfigError(
                f"eval_seeds = {seeds!r} must be a non-empty list of integers >= 0 (the reset "
                "seeds of the greedy evaluation episodes)"
            )
        selection = self.selection_seeds
        if not isinstance(selection, list | tuple) or not all(
            isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in selection
        ):
            raise ConfigError(
                f"selection_seeds = {selection!r} must be a list of integers >= 0 (reset seeds "
                "of the policy-selection episodes; empty for none)"
            )
        for key in ("selection_start_noise", "start_noise"):
            noise = getattr(self, key)
            if (
                not isinstance(noise, list | tuple)
                or len(noise) != 2
                or not all(
                    isinstance(n, int | float) and not isinstance(n, bool) and 0 <= n < math.inf
                    for n in noise
                )
            ):
                raise ConfigError(
                    f"{key} = {noise!r} must be [position m, heading rad], both finite and >= 0"
                )
        v = self.verification_starts
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ConfigError(f"verification_starts = {v!r} must be an integer >= 0")
        if v and not (self.selection_seeds and any(self.selection_start_noise)):
            raise ConfigError(
                f"verification_starts = {v} verifies the selection on more perturbed starts: "
                "it needs selection_seeds and a selection_start_noise on a fixed scenario"
            )
        if not (
            isinstance(self.success_threshold, int | float) and 0 < self.success_threshold <= 1
        ):
            raise ConfigError(f"success_threshold = {self.success_threshold!r} must be in (0, 1]")
        for key, value in self.agent.items():
            if key in _AGENT_INTS and (isinstance(value, bool) or not isinstance(value, int)):
                raise ConfigError(f"agent.{key} = {value!r} must be an integer")
            if key in _AGENT_INT_LISTS and (
                not isinstance(value, list | tuple)
                or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)
            ):
                raise ConfigError(f"agent.{key} = {value!r} must be a list of integers")
        try:
            self.dqn_config()
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"agent: {exc}") from None

    def _check_method(self) -> None:
        if self.method not in METHODS:
            raise ConfigError(f"method = {self.method!r} must be one of {METHODS}")
        tables = {"distill": self.distill, "finetune": self.finetune}
        if self.method != "distill":
            given = [name for name, table in tables.items() if table]
            if given:
                raise ConfigError(
                    f"[{given[0]}] is a setting of method = 'distill', not {self.method!r}"
                )
            if self.eval_conditions:
                raise ConfigError("eval_conditions is a setting of method = 'distill'")
            return
        defaults = TrainConfig.__dataclass_fields__
        for key in DQN_ONLY:
            default = defaults[key].default
            default = defaults[key].default_factory() if default is dataclasses.MISSING else default
            if getattr(self, key) != default:
                raise ConfigError(
                    f"{key} = {getattr(self, key)!r} is a setting of method = 'dqn'; a 'distill' "
                    "run's budget is [distill].iterations and [finetune].updates"
                )
        missing = object()
        other = sorted(
            k
            for k, v in self.agent.items()
            if k not in NETWORK_KEYS and AGENT_DEFAULTS.get(k, missing) != v
        )
        if other:
            raise ConfigError(
                f"agent keys {other} are settings of method = 'dqn'; a 'distill' run takes only "
                f"the network's {list(NETWORK_KEYS)} from [agent]"
            )
        try:
            distill, finetune = self.distill_settings(), self.finetune_settings()
        except (ValueError, TypeError) as exc:
            raise ConfigError(str(exc)) from None
        if bool(finetune.start_from) == (distill.iterations > 0):
            raise ConfigError(
                f"distill.iterations = {distill.iterations} with finetune.start_from = "
                f"{finetune.start_from!r}: a run either distills (iterations >= 1) or fine-tunes "
                "a given policy (start_from set, iterations = 0)"
            )
        conditions = self.eval_conditions
        if not isinstance(conditions, list | tuple) or not all(
            isinstance(c, list | tuple)
            and len(c) == 3
            and all(isinstance(v, int | float) and not isinstance(v, bool) for v in c)
            and all(0.0 <= v < math.inf for v in c)
            for c in conditions
        ):
            raise ConfigError(
                f"eval_conditions = {conditions!r} must be a list of [actuation delay s, sensor "
                "latency s, disturbance gain], each finite and >= 0"
            )

    def distill_settings(self):
        from .student_config import DistillSettings, settings_from

        return settings_from(DistillSettings, self.distill, "distill")

    def finetune_settings(self):
        from .student_config import FinetuneSettings, settings_from

        return settings_from(FinetuneSettings, self.finetune, "finetune")

    def dqn_config(self) -> DQNConfig:
        return DQNConfig(**{**self.agent, "seed": self.seed})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "config") -> TrainConfig:
        allowed = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - allowed)
        if unknown:
            raise ConfigError(f"{source}: unknown keys {unknown}; allowed: {sorted(allowed)}")
        try:
            return cls(**data)
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None

    def replace(self, **changes: Any) -> TrainConfig:
        return TrainConfig.from_dict({**self.to_dict(), **changes})


# DQNConfig fields that must be integers in a config file (eps_decay may be any real number)
_AGENT_INTS = {f.name for f in dataclasses.fields(DQNConfig) if f.type == "int"} - {
    "seed",
    "eps_decay",
}
_AGENT_INT_LISTS = {f.name for f in dataclasses.fields(DQNConfig) if f.type == "tuple[int, ...]"}


def _check_name(name: object) -> None:
    """A run name becomes a folder name (``runs/NAME-seedS``): one plain path component."""
    if not isinstance(name, str) or not name:
        raise ConfigError(f"name = {name!r} must be a non-empty string")
    if "/" in name or "\\" in name or ".." in name or any(ord(c) < 0x20 for c in name):
        raise ConfigError(
            f"name = {name!r} must not contain '/', '\\', '..' or control characters: it "
            "names the run's folder (runs/NAME-seedS), which must stay inside runs/"
        )


def resolved(config: TrainConfig) -> TrainConfig:
    """The configuration with every default written out (``ENV_DEFAULTS`` for the env, the
    ``DQNConfig`` defaults for the agent); an env default of None stays unset."""
    env = {k: v for k, v in ENV_DEFAULTS.items() if v is not None}
    env.update({k: v for k, v in config.env.items() if v is not None})  # None: the default
    env = {k: list(v) if isinstance(v, tuple) else v for k, v in env.items()}
    from .student_config import as_table

    agent = as_table(config.dqn_config())
    agent.pop("seed")
    if agent["max_grad_norm"] is None:
        agent["max_grad_norm"] = math.inf  # "no clipping" in a form TOML can hold
    if config.method != "distill":
        return config.replace(env=env, agent=agent)
    agent = {k: agent[k] for k in NETWORK_KEYS if k in agent}
    distill, finetune = as_table(config.distill_settings()), as_table(config.finetune_settings())
    return config.replace(env=env, agent=agent, distill=distill, finetune=finetune)


def read_toml(path: str | os.PathLike) -> dict[str, Any]:
    try:
        return tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read config: {_reason(exc)}") from None


def load_config(path: str | os.PathLike) -> TrainConfig:
    """A TOML file; keys not given take the defaults (agent keys merge over AGENT_DEFAULTS)."""
    path = Path(path)
    data = read_toml(path)
    if isinstance(data.get("agent"), dict):  # anything else is refused by TrainConfig
        data["agent"] = {**AGENT_DEFAULTS, **data["agent"]}
    return TrainConfig.from_dict(data, source=str(path))


def _plain(value: Any, key: str) -> Any:
    """``value`` as the Python types TOML writes (numpy scalars and tuples too)."""
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, numbers.Integral):  # also numpy integers
        return int(value)
    if isinstance(value, numbers.Real):  # also numpy floats
        return float(value)
    if isinstance(value, str):
        return value
    if isinstance(value, list | tuple):
        return [_plain(v, key) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v, f"{key}.{k}") for k, v in value.items() if v is not None}
    if value is None:
        raise ConfigError(f"{key}: TOML has no null; leave the key out instead")
    raise ConfigError(f"{key}: cannot write {type(value).__name__} to TOML")


def to_toml(config: TrainConfig) -> str:
    """The configuration as TOML: every setting written out (``resolved`` first for the
    defaults), None inside [env] and [agent] left out."""
    data = config.to_dict()
    # the other method's settings, all at their defaults, are not written
    others = DQN_ONLY if config.method == "distill" else ("distill", "finetune", "eval_conditions")
    for key in others:
        del data[key]
    # None inside [env] and [agent] means "the default": left out, as TOML has no null
    return tomli_w.dumps({k: _plain(v, k) for k, v in data.items()})


def as_toml_data(config: TrainConfig) -> dict[str, Any]:
    """``config`` as its TOML file reads back (tuples as lists, None left out)."""
    return tomllib.loads(to_toml(config))


def _reason(exc: Exception) -> str:
    """An error's reason without the "[Errno N]" and the path the message already names."""
    return exc.strerror.lower() if isinstance(exc, OSError) and exc.strerror else str(exc)
