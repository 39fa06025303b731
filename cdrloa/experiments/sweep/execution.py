"""Running a sweep: one trial per worker task (``run_trial``: train or reuse the run, then
validate it), all trials on a backend (``run_sweep``, a Ray Tune grid on Ray), and the outcome
(``SweepOutcome``); the summary is then written by ``report.write_summary``."""

from __future__ import annotations

import json
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ...util.atomic import write_text_atomic
from .report import write_summary
from .spec import RESULT_KEYS, Sweep, Trial, load_sweep

if TYPE_CHECKING:
    from ...backend import Backend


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
        out.update(
            status="failed", error=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc()
        )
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
        run=trial.run_dir,
        fmu=trial.plant_fmu,
        scenarios=v.scenarios,
        disturbance=v.disturbance,
        families=v.families,
        seed=v.seed,
        batch_size=v.batch_size,
        steps=v.steps,
        report=trial.run_dir / "validation",
        figures=False,
    )
    nominal = outcome.results[0].summary
    result = {
        "validation_success": nominal["success"]["rate"],
        "validation_collision": nominal["collision"]["rate"],
    }
    write_text_atomic(cache, json.dumps({"stamp": stamp, "result": result}, indent=2) + "\n")
    return result


def trial_checkpoint_files(trial: Trial) -> list[Path]:
    """What a Ray Tune trial reports as its checkpoint (the run directory stays the truth)."""
    return [trial.run_dir / n for n in ("summary.json", "policy.pt", "config.toml")]


@dataclass
class SweepOutcome:
    sweep: Sweep
    results: list[dict]  # one per trial, in trial order
    ranking: list[dict]  # one per configuration, best first
    out: Path

    @property
    def failed(self) -> list[tuple[Trial, dict]]:
        return [
            (t, r)
            for t, r in zip(self.sweep.trials, self.results, strict=True)
            if r.get("status") != "ok"
        ]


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
    which is used as it is and left open) and write the summary.

    One sweep per ``out`` at a time: the sweep holds ``out/.lock`` (the training lock,
    ``cdrloa.training.rundir.lock_run_dir``) from its checks to its summary, and a second sweep
    on the same ``out`` is refused at once (``RunLockedError`` naming the holder's pid), before
    it touches a trial: two sweeps would train the same trials at once, each seeing the other's
    trials as locked and reporting them failed."""
    from ...backend.base import check_workers
    from ...fmi.builder import ensure_fmu
    from ...training.rundir import lock_run_dir

    if not isinstance(sweep, Sweep):
        sweep = load_sweep(sweep)
    check_workers(workers)  # bad input writes nothing: before the lock makes out/
    out = Path(out)
    plant = str(ensure_fmu().resolve())  # once here: the workers do not race to build it
    with lock_run_dir(out, role="sweep", hint=LOCK_HINT):
        return _run_locked(sweep, out, plant, backend, workers, progress, max_retries)


LOCK_HINT = "one sweep per --out at a time. Wait for it to finish, or use another --out"


def _run_locked(sweep, out, plant, backend, workers, progress, max_retries) -> SweepOutcome:
    from ...backend import DEFAULT_MAX_RETRIES, using_backend
    from ...training.rundir import check_same_run

    trials = sweep.make_trials(out, plant if sweep.validation else None)
    for t in trials:  # before any training: never reuse runs with other settings
        check_same_run(
            t.run_dir, t.config, "sweep", hint=f"Use another --out, or delete {t.run_dir}"
        )
    write_text_atomic(out / "sweep.json", json.dumps(_sweep_json(sweep), indent=2) + "\n")
    retries = DEFAULT_MAX_RETRIES if max_retries is None else max_retries
    bar = _progress(len(trials), progress)
    on_result = _reporter(bar, trials)
    try:
        with using_backend(backend, workers, max_retries=retries, tune=True) as runner:
            if runner.name == "ray":
                results = runner.tune_map(
                    run_trial,
                    trials,
                    storage_path=out / "tune",
                    trial_names=[t.id for t in trials],
                    checkpoint_files=trial_checkpoint_files,
                    on_result=on_result,
                )
                # a restored experiment keeps its finished trials: their runs must still be there
                gone = [
                    i
                    for i, r in enumerate(results)
                    if isinstance(r, dict)
                    and r.get("status") == "ok"
                    and not (trials[i].run_dir / "summary.json").exists()
                ]
                for i, r in zip(
                    gone, runner.map(run_trial, [trials[i] for i in gone]), strict=True
                ):
                    results[i] = r
            else:
                order = sorted(range(len(trials)), key=lambda i: -trials[i].config.episodes)
                done = runner.map(
                    run_trial,
                    [trials[i] for i in order],
                    return_exceptions=True,
                    on_result=lambda k, r: on_result(order[k], r),
                )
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
        ],
    }
