"""Sweep files: their parsing and checks (``load_sweep``, ``parse_sweep``), the configurations
they expand to (grid or random search) and the trials (``Sweep.make_trials``). The file format
is in ``cdrloa.experiments.sweep``'s docstring."""

from __future__ import annotations

import copy
import itertools
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ...training.config import ConfigError, TrainConfig, load_config, resolved
from ...training.presets import preset

SETTINGS = ("name", "base", "seeds", "search", "samples", "seed", "validation")
SEARCHES = ("grid", "random")
DISTRIBUTIONS = ("uniform", "loguniform", "randint")
VALIDATION_KEYS = ("scenarios", "disturbance", "families", "seed", "batch_size", "steps")
MAX_TRIALS = 10_000


@dataclass(frozen=True)
class Validation:
    scenarios: str = "random:200"
    disturbance: str | float = "off"
    families: tuple[str, ...] = ()
    seed: int = 0
    batch_size: int = 128
    steps: int = 50

    def as_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class Trial:
    """One training run of a sweep: configuration ``index`` with ``seed``."""

    index: int
    seed: int
    params: dict  # the swept keys' values, dotted keys
    config: TrainConfig
    run_dir: Path  # absolute
    validation: Validation | None = None
    plant_fmu: str | None = None  # for the validation

    @property
    def id(self) -> str:
        return trial_id(self.index, self.seed)


def trial_id(index: int, seed: int) -> str:
    return f"c{index:03d}-s{seed}"


@dataclass
class Sweep:
    name: str
    base: TrainConfig
    base_source: str
    seeds: list[int]
    search: str
    configurations: list[dict]  # dotted key -> value, swept and fixed alike
    swept: list[str]  # the keys with more than one candidate
    validation: Validation | None = None
    samples: int | None = None
    sample_seed: int = 0
    trials: list[Trial] = field(default_factory=list)

    def make_trials(self, out: Path, plant_fmu: str | None = None) -> list[Trial]:
        out = Path(out).resolve()
        self.trials = [
            Trial(
                i,
                s,
                params,
                trial_config(self.base, params, s, f"{self.name}-c{i:03d}"),
                out / "trials" / trial_id(i, s),
                self.validation,
                plant_fmu,
            )
            for i, params in enumerate(self.configurations)
            for s in self.seeds
        ]
        return self.trials


# --- reading a sweep file ----------------------------------------------------------------------


def load_sweep(path: str | Path) -> Sweep:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the sweep file: {_reason(exc)}") from None
    try:
        return parse_sweep(data, path.stem, path.parent)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def parse_sweep(data: dict, default_name: str = "sweep", folder: Path = Path(".")) -> Sweep:
    data = copy.deepcopy(data)
    name = data.pop("name", default_name)
    base_spec = data.pop("base", "paper")
    if not isinstance(base_spec, str) or not base_spec:
        raise ConfigError(f"base = {base_spec!r} must be a preset name or a TOML file")
    if base_spec.endswith(".toml"):
        base_path = Path(base_spec) if Path(base_spec).is_absolute() else folder / base_spec
        base = load_config(base_path)
    else:
        base = preset(base_spec)
    seeds = _seeds(data.pop("seeds", 1))
    search = data.pop("search", "grid")
    if search not in SEARCHES:
        raise ConfigError(f"search = {search!r} must be one of {SEARCHES}")
    samples = data.pop("samples", None)
    sample_seed = data.pop("seed", 0)
    if _not_int(sample_seed) or sample_seed < 0:
        raise ConfigError(f"seed = {sample_seed!r} (of the random search) must be an integer >= 0")
    validation = _validation(data.pop("validation", None))
    params = _flatten(data)
    for key in ("seed", "name"):
        params.pop(key, None)  # popped above as sweep settings; nested ones are refused below
    for key in params:
        if key.split(".")[0] in ("seed", "name"):
            raise ConfigError(f"{key}: set by the sweep (seeds, name), not a swept key")
    base_values = resolved(base).to_dict()  # every default spelled out: which keys hold lists
    candidates: dict[str, list] = {}
    for key, value in params.items():
        current = _lookup(base_values, key)
        if isinstance(value, list):
            if not value:
                raise ConfigError(f"{key} = []: give at least one candidate")
            if isinstance(current, list | tuple) and not all(isinstance(v, list) for v in value):
                raise ConfigError(
                    f"{key} is a list setting: give its candidates as a list of lists, e.g. "
                    f"{key} = [{_toml_list(current)}]"
                )
            candidates[key] = value
        elif _is_distribution(value):
            if search != "random":
                raise ConfigError(f'{key} = {value!r}: distributions need search = "random"')
            candidates[key] = [value]  # drawn per sample
        else:
            candidates[key] = [value]
    if search == "grid":
        if samples is not None:
            raise ConfigError('samples is for search = "random"')
        keys = list(candidates)
        configurations = [
            dict(zip(keys, combo, strict=True)) for combo in itertools.product(*candidates.values())
        ]
    else:
        if _not_int(samples) or samples < 1:
            raise ConfigError(f"samples = {samples!r} must be a positive integer (random search)")
        configurations = _draw(candidates, samples, sample_seed)
    if len(configurations) * len(seeds) > MAX_TRIALS:
        raise ConfigError(
            f"{len(configurations)} configurations × {len(seeds)} seeds: more than {MAX_TRIALS} "
            "trials"
        )
    swept = [k for k in candidates if len({_key(c[k]) for c in configurations}) > 1]
    sweep = Sweep(
        name,
        base,
        base_spec,
        seeds,
        search,
        configurations,
        swept,
        validation,
        samples,
        sample_seed,
    )
    for i, params in enumerate(configurations):  # every configuration valid before any run
        trial_config(base, params, seeds[0], f"{name}-c{i:03d}")
    return sweep


def _not_int(value: Any) -> bool:
    return isinstance(value, bool) or not isinstance(value, int)


def _seeds(value: Any) -> list[int]:
    if not _not_int(value):
        if value < 1:
            raise ConfigError(f"seeds = {value} must be at least 1")
        return list(range(value))
    if (
        isinstance(value, list)
        and value
        and all(not _not_int(s) and s >= 0 for s in value)
        and len(set(value)) == len(value)
    ):
        return list(value)
    raise ConfigError(f"seeds = {value!r} must be a count or a list of distinct integers >= 0")


def _validation(value: Any) -> Validation | None:
    if value is None:
        return None
    if not isinstance(value, dict):
        raise ConfigError("validation must be a table ([validation])")
    unknown = sorted(set(value) - set(VALIDATION_KEYS))
    if unknown:
        raise ConfigError(f"unknown [validation] keys {unknown}; allowed: {list(VALIDATION_KEYS)}")
    families = value.get("families", [])
    if isinstance(families, str):
        families = [f for f in families.split(",") if f]
    from ...validate.runner import FAMILIES

    if families == ["all"]:
        families = list(FAMILIES)
    unknown = sorted(set(families) - set(FAMILIES))
    if unknown:
        raise ConfigError(f"validation.families: unknown {unknown}; known: {list(FAMILIES)}")
    from ...world.sets import parse_scenarios

    scenarios = value.get("scenarios", Validation.scenarios)
    try:
        parse_scenarios(scenarios)
        from ...validate.command import disturbance_gain

        disturbance_gain(value.get("disturbance", "off"))
    except ValueError as exc:
        raise ConfigError(f"[validation]: {exc}") from None
    for key in ("seed", "batch_size", "steps"):
        if key in value and (_not_int(value[key]) or value[key] < (0 if key == "seed" else 1)):
            raise ConfigError(f"validation.{key} = {value[key]!r} must be a positive integer")
    return Validation(**{**value, "families": tuple(families)})


def _flatten(data: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, dict) and not _is_distribution(value):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[prefix + key] = value
    return out


def _is_distribution(value: Any) -> bool:
    return isinstance(value, dict) and len(value) == 1 and next(iter(value)) in DISTRIBUTIONS


_MISSING = object()


def _lookup(data: dict, dotted: str) -> Any:
    for part in dotted.split("."):
        if not isinstance(data, dict) or part not in data:
            return _MISSING
        data = data[part]
    return data


def _toml_list(value) -> str:
    return "[" + ", ".join(str(v) for v in value) + "]"


def _key(value: Any) -> str:
    return json.dumps(value, sort_keys=True)


def _draw(candidates: dict[str, list], samples: int, seed: int) -> list[dict]:
    """``samples`` distinct configurations, each key drawn on its own."""
    rng = np.random.default_rng(seed)
    finite = all(not _is_distribution(c[0]) for c in candidates.values())
    space = math.prod(len(c) for c in candidates.values()) if finite else math.inf
    if samples > space:
        raise ConfigError(
            f"samples = {samples} but the candidates make only {space} distinct configurations "
            '(use search = "grid")'
        )
    out, seen = [], set()
    for _ in range(1000 * samples):
        if len(out) == samples:
            break
        config = {k: _sample(c, rng) for k, c in candidates.items()}
        if _key(config) not in seen:
            seen.add(_key(config))
            out.append(config)
    return out


def _sample(candidates: list, rng: np.random.Generator) -> Any:
    if len(candidates) == 1 and _is_distribution(candidates[0]):
        ((kind, bounds),) = candidates[0].items()
        if not (
            isinstance(bounds, list)
            and len(bounds) == 2
            and all(isinstance(b, int | float) and not isinstance(b, bool) for b in bounds)
            and bounds[0] <= bounds[1]
        ):
            raise ConfigError(f"{{ {kind} = {bounds!r} }}: the bounds must be [low, high]")
        lo, hi = bounds
        if kind == "uniform":
            return float(rng.uniform(lo, hi))
        if kind == "loguniform":
            if lo <= 0:
                raise ConfigError(f"{{ loguniform = {bounds!r} }}: the bounds must be > 0")
            return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
        if _not_int(lo) or _not_int(hi):
            raise ConfigError(f"{{ randint = {bounds!r} }}: the bounds must be integers")
        return int(rng.integers(lo, hi + 1))
    return copy.deepcopy(candidates[int(rng.integers(len(candidates)))])


def trial_config(base: TrainConfig, params: dict, seed: int, name: str) -> TrainConfig:
    """``base`` with the dotted ``params`` set, its seed and name."""
    data = base.to_dict()
    for dotted, value in params.items():
        *parents, leaf = dotted.split(".")
        node = data
        for part in parents:
            if part not in node or node[part] is None:
                node[part] = {}
            if not isinstance(node[part], dict):
                raise ConfigError(f"{dotted}: {part} is not a table")
            node = node[part]
        node[leaf] = copy.deepcopy(value)
    data.update(seed=seed, name=name)
    return TrainConfig.from_dict(data, source=f"sweep configuration {name}")


# what a trial's outcome holds (run_trial's dict, trials.csv's columns)
RESULT_KEYS = (
    "status",
    "first_success_episode",
    "reliable_success_episode",
    "final_success_rate",
    "episodes",
    "env_steps",
    "validation_success",
    "validation_collision",
    "error",
    "traceback",
)


def _reason(exc: Exception) -> str:
    """An error's reason without the "[Errno N]" and the path the message already names."""
    return exc.strerror.lower() if isinstance(exc, OSError) and exc.strerror else str(exc)
