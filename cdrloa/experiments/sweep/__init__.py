"""``cdrloa sweep SWEEP.toml``: a grid or random search over configuration keys × seeds.

A sweep file::

    name = "lr-x-reward"          # default: the file's name
    base = "smoke"                # a preset, or a run configuration TOML (relative to this file)
    seeds = 3                     # seeds 0, 1, 2 (or a list: [0, 7])
    search = "grid"               # or "random", with samples = N and seed = S
    episodes = 40                 # a single value: the same in every trial
    agent.lr = [1e-3, 5e-4]       # a list: the candidates of a swept key
    env.reward = ["basic", "comprehensive"]

    [validation]                  # optional: each trial's policy is validated in closed loop
    scenarios = "random:100:7"    # and the configurations are ranked by its success rate
    disturbance = "off"
    families = []

Every key that is not a sweep setting (``name``, ``base``, ``seeds``, ``search``, ``samples``,
``seed``, ``validation``) is a run configuration key, dotted for the ``agent`` and ``env``
tables: a list gives its candidates (a list-valued setting such as ``eval_seeds``: a list of
lists), anything else is fixed. ``search = "random"`` draws ``samples`` distinct
configurations (with ``seed``) from the candidate lists and from ``{ uniform = [a, b] }``,
``{ loguniform = [a, b] }`` or ``{ randint = [a, b] }`` (both ends included).

Layout of ``OUT``: ``trials/c<k>-s<seed>/`` (an ordinary run directory per configuration k and
seed: a finished trial is reused, a partial one resumed from its checkpoint, so a sweep can be
stopped and run again), ``sweep.json`` (the trials), ``trials.csv``, ``summary.md`` and
``summary.csv`` (the configurations ranked: by the median episode of reliable success, or by
validation success when a validation set is configured), ``summary.png``, ``errors/``
(traceback of each failed trial) and, with ``--backend ray``, ``tune/`` (the Ray Tune
experiment: results and checkpoints, restored when the same sweep is run again).

A failed trial does not stop the others; it is reported with its error and ``cdrloa sweep``
exits 1 once all trials have finished.
"""

from __future__ import annotations

import copy
import csv
import io
import itertools
import json
import math
import tomllib
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ...training.config import ConfigError, TrainConfig, load_config
from ...training.presets import preset
from ...util.atomic import atomic_open, remove_stale_temp_files, write_text_atomic
from ...util.stats import iqm, median

if TYPE_CHECKING:
    from ...backend import Backend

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
            )  # fmt: skip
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
        raise ConfigError(f"{path}: cannot read the sweep file: {exc}") from None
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
    from ...training.config import resolved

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
        configurations = [dict(zip(keys, combo, strict=True))
                          for combo in itertools.product(*candidates.values())]  # fmt: skip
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
    sweep = Sweep(name, base, base_spec, seeds, search, configurations, swept, validation,
                  samples, sample_seed)  # fmt: skip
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
    if (isinstance(value, list) and value and all(not _not_int(s) and s >= 0 for s in value)
            and len(set(value)) == len(value)):  # fmt: skip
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
        (kind, bounds), = candidates[0].items()  # fmt: skip
        if not (isinstance(bounds, list) and len(bounds) == 2
                and all(isinstance(b, int | float) and not isinstance(b, bool) for b in bounds)
                and bounds[0] <= bounds[1]):  # fmt: skip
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


# --- one trial (runs on a worker) --------------------------------------------------------------

RESULT_KEYS = ("status", "first_success_episode", "reliable_success_episode",
               "final_success_rate", "episodes", "env_steps", "validation_success",
               "validation_collision", "error", "traceback")  # fmt: skip


def run_trial(trial: Trial) -> dict:
    """Train (or reuse, or resume) one trial's run and validate it; the outcome as a dict. An
    error is caught and returned (``status = "failed"``): the other trials go on."""
    from ...training.rundir import read_summary
    from ...training.train import train_or_reuse

    out: dict[str, Any] = dict.fromkeys(RESULT_KEYS)
    try:
        run_dir = train_or_reuse(trial.config, trial.run_dir)
        summary = read_summary(run_dir / "summary.json")
        out.update(
            status="ok",
            first_success_episode=summary.get("first_success_episode"),
            reliable_success_episode=summary.get("reliable_success_episode"),
            final_success_rate=summary.get("final_success_rate"),
            episodes=summary.get("episodes"),
            env_steps=summary.get("env_steps"),
        )
        if trial.validation is not None:
            out.update(_validate_trial(trial))
    except Exception as exc:
        out.update(status="failed", error=f"{type(exc).__name__}: {exc}",
                   traceback=traceback.format_exc())  # fmt: skip
    return out


def _validate_trial(trial: Trial) -> dict:
    """The trial's torch policy in closed loop on the sweep's validation set (reused when the
    run and the set are unchanged: both are deterministic)."""
    from ...validate.command import validate

    v = trial.validation
    cache = trial.run_dir / "validation.json"
    policy = trial.run_dir / "policy.pt"
    stamp = {"validation": v.as_dict(), "policy_mtime_ns": policy.stat().st_mtime_ns}
    if cache.exists():
        try:
            saved = json.loads(cache.read_text())
            if saved.get("stamp") == stamp:
                return saved["result"]
        except (OSError, ValueError, KeyError):
            pass
    outcome = validate(
        run=trial.run_dir, fmu=trial.plant_fmu, scenarios=v.scenarios, disturbance=v.disturbance,
        families=v.families, seed=v.seed, batch_size=v.batch_size, steps=v.steps,
        report=trial.run_dir / "validation", figures=False,
    )  # fmt: skip
    nominal = outcome.results[0].summary
    result = {"validation_success": nominal["success"]["rate"],
              "validation_collision": nominal["collision"]["rate"]}  # fmt: skip
    write_text_atomic(cache, json.dumps({"stamp": stamp, "result": result}, indent=2) + "\n")
    return result


def trial_checkpoint_files(trial: Trial) -> list[Path]:
    """What a Ray Tune trial reports as its checkpoint (the run directory stays the truth)."""
    return [trial.run_dir / n for n in ("summary.json", "policy.pt", "config.toml")]


# --- the sweep ---------------------------------------------------------------------------------


@dataclass
class SweepOutcome:
    sweep: Sweep
    results: list[dict]  # one per trial, in trial order
    ranking: list[dict]  # one per configuration, best first
    out: Path

    @property
    def failed(self) -> list[tuple[Trial, dict]]:
        return [(t, r) for t, r in zip(self.sweep.trials, self.results, strict=True)
                if r.get("status") != "ok"]  # fmt: skip


def run_sweep(
    sweep: Sweep | str | Path,
    out: str | Path,
    *,
    backend: str | Backend = "local",
    workers: int | None = None,
    progress: bool = True,
    max_retries: int | None = None,
) -> SweepOutcome:
    """Run every trial of ``sweep`` into ``out`` on ``backend`` (a name, or a ``Backend``,
    which is used as it is and left open) and write the summary."""
    from ...backend import DEFAULT_MAX_RETRIES, using_backend
    from ...fmi.builder import ensure_fmu
    from ...training.rundir import check_same_run

    if not isinstance(sweep, Sweep):
        sweep = load_sweep(sweep)
    out = Path(out)
    plant = str(ensure_fmu().resolve())  # once here: the workers do not race to build it
    trials = sweep.make_trials(out, plant if sweep.validation else None)
    for t in trials:  # before any training: never reuse runs with other settings
        check_same_run(t.run_dir, t.config, "sweep",
                       hint=f"Use another --out, or delete {t.run_dir}")  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "sweep.json", json.dumps(_sweep_json(sweep), indent=2) + "\n")
    retries = DEFAULT_MAX_RETRIES if max_retries is None else max_retries
    bar = _progress(len(trials), progress)
    on_result = _reporter(bar, trials)
    try:
        with using_backend(backend, workers, max_retries=retries, tune=True) as runner:
            if runner.name == "ray":
                results = runner.tune_map(
                    run_trial, trials, storage_path=out / "tune",
                    trial_names=[t.id for t in trials],
                    checkpoint_files=trial_checkpoint_files, on_result=on_result,
                )  # fmt: skip
                # a restored experiment keeps its finished trials: their runs must still be there
                gone = [i for i, r in enumerate(results) if isinstance(r, dict)
                        and r.get("status") == "ok"
                        and not (trials[i].run_dir / "summary.json").exists()]  # fmt: skip
                for i, r in zip(gone, runner.map(run_trial, [trials[i] for i in gone]),
                                strict=True):  # fmt: skip
                    results[i] = r
            else:
                order = sorted(range(len(trials)), key=lambda i: -trials[i].config.episodes)
                done = runner.map(run_trial, [trials[i] for i in order], return_exceptions=True,
                                  on_result=lambda k, r: on_result(order[k], r))  # fmt: skip
                results = [None] * len(trials)
                for k, i in enumerate(order):
                    results[i] = done[k]
    finally:
        bar.close()
    results = [_as_result(r) for r in results]
    ranking = write_summary(out, sweep, results)
    return SweepOutcome(sweep, results, ranking, out)


def _progress(total: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, unit="trial", desc="sweep", disable=not enabled)


def _reporter(bar, trials: list[Trial]) -> Callable[[int, Any], None]:
    def report(i: int, result: Any) -> None:
        result = _as_result(result)
        if result["status"] != "ok":
            bar.write(f"trial {trials[i].id} failed: {result['error']}")
        bar.update(1)

    return report


def _as_result(value: Any) -> dict:
    """A trial's result dict (Ray Tune adds its own keys: dropped), or a failure for an
    exception the backend returned (e.g. a worker that died on every attempt)."""
    if isinstance(value, BaseException):
        out = dict.fromkeys(RESULT_KEYS)
        text = getattr(value, "remote_traceback", None) or "".join(
            traceback.format_exception(type(value), value, value.__traceback__)
        )
        out.update(status="failed", error=f"{type(value).__name__}: {value}", traceback=text)
        return out
    return {k: value.get(k) for k in RESULT_KEYS}


def _sweep_json(sweep: Sweep) -> dict:
    return {
        "format": "cdrloa.sweep/1",
        "name": sweep.name,
        "base": sweep.base_source,
        "search": sweep.search,
        "samples": sweep.samples,
        "sample_seed": sweep.sample_seed,
        "seeds": sweep.seeds,
        "swept": sweep.swept,
        "validation": sweep.validation.as_dict() if sweep.validation else None,
        "trials": [
            {
                "id": t.id,
                "configuration": t.index,
                "seed": t.seed,
                "params": t.params,
                "run_dir": f"trials/{t.id}",
            }
            for t in sweep.trials
        ],  # fmt: skip
    }


# --- the summary -------------------------------------------------------------------------------


def rank(sweep: Sweep, results: list[dict]) -> list[dict]:
    """One row per configuration, best first: the lowest median episode of reliable success
    (runs that never got there count as budget + 1), ties by the higher final success rate; or,
    with a validation set, the highest mean validation success, ties by the reliable median.
    Configurations without a finished trial come last."""
    rows = []
    for i, params in enumerate(sweep.configurations):
        pairs = [(t, r) for t, r in zip(sweep.trials, results, strict=True) if t.index == i]
        ok = [(t, r) for t, r in pairs if r["status"] == "ok"]
        budget = pairs[0][0].config.episodes
        reliable = [r["reliable_success_episode"] for _, r in ok]
        censored = [x if x is not None else budget + 1 for x in reliable]
        firsts = [r["first_success_episode"] for _, r in ok if r["first_success_episode"]]
        validation = [r["validation_success"] for _, r in ok if r["validation_success"] is not None]
        rows.append({
            "configuration": f"c{i:03d}",
            "params": {k: params[k] for k in sweep.swept},
            "seeds": len(pairs),
            "finished": len(ok),
            "failed": len(pairs) - len(ok),
            "budget": budget,
            "reliable_success_median": median(censored),
            "reliable_success_iqm": iqm(censored),
            "reliable_per_seed": [None if x is None else int(x) for x in reliable],
            "first_success_median": median(firsts),
            "final_success_rate": float(np.mean([r["final_success_rate"] for _, r in ok]))
            if ok else math.nan,
            "validation_success": float(np.mean(validation)) if validation else math.nan,
            "validation_per_seed": validation,
        })  # fmt: skip

    def key(row: dict) -> tuple:
        def low(x: float) -> float:  # NaN (nothing finished) sorts last
            return math.inf if math.isnan(x) else x

        if sweep.validation is not None:
            return (low(-row["validation_success"]), low(row["reliable_success_median"]))
        return (low(row["reliable_success_median"]), low(-row["final_success_rate"]))

    ranked = sorted(rows, key=key)  # stable: ties keep the configuration order
    for n, row in enumerate(ranked, start=1):
        row["rank"] = n
    return ranked


SUMMARY_COLUMNS = (
    ("rank", "rank", "{}"),
    ("configuration", "configuration", "{}"),
    ("params", "swept values", "{}"),
    ("finished", "finished seeds", "{}"),
    ("failed", "failed seeds", "{}"),
    ("budget", "episode budget", "{}"),
    ("reliable_success_median", "episodes to reliable success (median)", "{:.0f}"),
    ("reliable_success_iqm", "reliable (IQM)", "{:.0f}"),
    ("reliable_per_seed", "reliable per seed", "{}"),
    ("first_success_median", "first success (median)", "{:.0f}"),
    ("final_success_rate", "final success rate", "{:.2f}"),
    ("validation_success", "validation success", "{:.3f}"),
)


def _cell(fmt: str, value: Any) -> str:
    if isinstance(value, float) and math.isnan(value):
        return "–"
    if isinstance(value, dict):
        return ", ".join(f"{k} = {_short(v)}" for k, v in value.items()) or "–"
    if isinstance(value, list):
        return " ".join("–" if v is None else _short(v) for v in value) or "–"
    return fmt.format(value)


def _short(value: Any) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def write_summary(out: Path, sweep: Sweep, results: list[dict]) -> list[dict]:
    """trials.csv, summary.md, summary.csv, summary.png and errors/ (see the module doc)."""
    out = Path(out)
    remove_stale_temp_files(out)
    ranking = rank(sweep, results)
    columns = [c for c in SUMMARY_COLUMNS
               if sweep.validation is not None or c[0] != "validation_success"]  # fmt: skip
    # per trial
    buffer = io.StringIO()
    fields = ["trial", "configuration", "seed", *sweep.swept,
              *(k for k in RESULT_KEYS if k != "traceback")]  # fmt: skip
    writer = csv.DictWriter(buffer, fieldnames=fields, lineterminator="\n")
    writer.writeheader()
    for t, r in zip(sweep.trials, results, strict=True):
        writer.writerow({"trial": t.id, "configuration": f"c{t.index:03d}", "seed": t.seed,
                         **{k: _csv_value(t.params[k]) for k in sweep.swept},
                         **{k: r[k] for k in RESULT_KEYS if k != "traceback"}})  # fmt: skip
    write_text_atomic(out / "trials.csv", buffer.getvalue())
    # per configuration, ranked
    buffer = io.StringIO()
    keys = [k for k, _, _ in columns]
    writer = csv.DictWriter(buffer, fieldnames=keys, lineterminator="\n")
    writer.writeheader()
    for row in ranking:
        writer.writerow({k: _csv_value(row[k]) for k in keys})
    write_text_atomic(out / "summary.csv", buffer.getvalue())
    by = ("mean closed-loop validation success on " + sweep.validation.scenarios
          if sweep.validation else "the median episode of reliable success")  # fmt: skip
    lines = [
        f"# Sweep {sweep.name}",
        "",
        f"Base `{sweep.base_source}`, {sweep.search} search, {len(sweep.configurations)} "
        f"configurations × seeds {sweep.seeds} = {len(sweep.trials)} trials; ranked by {by}. "
        "*Reliable* success: the first of "
        f"{sweep.base.reliable_window} consecutive successful greedy evaluations; runs that "
        "never got there count as budget + 1.",
        "",
        "| " + " | ".join(h for _, h, _ in columns) + " |",
        "|" + "---|" * len(columns),
    ]
    for row in ranking:
        lines.append("| " + " | ".join(_cell(f, row[k]) for k, _, f in columns) + " |")
    failed = [(t, r) for t, r in zip(sweep.trials, results, strict=True) if r["status"] != "ok"]
    errors = out / "errors"
    if failed:
        errors.mkdir(exist_ok=True)
        lines += ["", f"## Failed trials ({len(failed)} of {len(sweep.trials)})", ""]
        for t, r in failed:
            swept = {k: t.params[k] for k in sweep.swept}
            lines.append(f"- `{t.id}` ({_cell('{}', swept)}): {r['error']} "
                         f"(traceback: `errors/{t.id}.txt`)")  # fmt: skip
            write_text_atomic(errors / f"{t.id}.txt", (r.get("traceback") or r["error"]) + "\n")
    lines += ["", "Files: `trials.csv` (every trial), `summary.csv` (this table), "
              "`summary.png`, `trials/<trial>/` (the run directories)."]  # fmt: skip
    write_text_atomic(out / "summary.md", "\n".join(lines) + "\n")
    plot_ranking(out / "summary.png", sweep, ranking)
    return ranking


def _csv_value(value: Any) -> Any:
    if isinstance(value, dict | list):
        return json.dumps(value)
    return value


def plot_ranking(path: Path, sweep: Sweep, ranking: list[dict]) -> None:
    from matplotlib.figure import Figure

    validation = sweep.validation is not None
    metric = "validation_success" if validation else "reliable_success_median"
    per_seed = "validation_per_seed" if validation else "reliable_per_seed"
    n = len(ranking)
    fig = Figure(figsize=(8, 1.2 + 0.35 * n))
    ax = fig.subplots()
    labels = [f"#{r['rank']} {r['configuration']}  {_cell('{}', r['params'])}" for r in ranking]
    y = np.arange(n)[::-1]
    values = [r[metric] for r in ranking]
    ax.barh(y, [0 if math.isnan(v) else v for v in values], color="tab:blue", alpha=0.5)
    for yi, r in zip(y, ranking, strict=True):
        seeds = [(x if x is not None else r["budget"] + 1) for x in r[per_seed]]
        ax.plot(seeds, [yi] * len(seeds), "o", color="black", ms=3)
        if r["failed"]:
            ax.annotate(f"{r['failed']} failed", (0, yi), xytext=(3, 0), va="center",
                        textcoords="offset points", color="tab:red", fontsize=7)  # fmt: skip
    ax.set_yticks(y, labels, fontsize=7)
    ax.set_xlabel(
        "validation success rate (mean; dots: seeds)"
        if validation
        else "episodes to reliable success (median; dots: seeds; budget + 1: never)"
    )
    ax.set_title(f"sweep {sweep.name}: best first", fontsize=9)
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png", dpi=110, bbox_inches="tight")
