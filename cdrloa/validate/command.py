"""``validate(...)``: one controller (``policy.onnx``, a Controller.fmu, or a run's torch
policy) flown against the vessel FMU over scenario sets and robustness families; a report and a
verdict. ``cdrloa validate`` is this function on the command line."""

from __future__ import annotations

import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from ..backend import Backend, at_worker_exit, using_backend
from ..cosim.trace import EpisodeTrace
from ..fmi import builder as fmu_builder
from ..policy.metadata import PolicyMetadata, PolicyMetadataError
from ..world.sets import DrawnSet, parse_scenarios
from .closed_loop import Conditions, PolicyLoop, perturbed_start
from .policies import onnx_policy, torch_policy
from .report import ReportFolder, ReportFolderError, ValidationInfo
from .runner import (
    FamilyError,
    RunResult,
    Thresholds,
    check_families,
    measure_episodes,
    plan,
    run_result,
    validate_runs,
)

ORDERS = ("gauss-seidel", "jacobi")
# what a local worker process imports before its first task (the forkserver's preload, when
# this command starts it): the validator's code, not torch (as the training commands' workers
# import) and not onnxruntime (it starts a thread at import, which a fork would not copy)
WORKER_PRELOAD = ("cdrloa.backend.local", "cdrloa.validate.closed_loop", "cdrloa.validate.runner")


class ValidationInputError(ValueError):
    """A file, option or combination the validator cannot use; the message names it."""


@dataclass
class ValidationOutcome:
    info: ValidationInfo
    results: list[RunResult]
    report: Path | None

    @property
    def passed(self) -> bool:
        return self.info.passed


MAX_SEED = 2**63 - 1  # what the README bounds seeds by (numpy takes larger, the CLI does not)


def _check_arguments(seed, families) -> None:
    """``--seed`` and ``--families``, checked before any file is opened (exit 2)."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise ValidationInputError(f"--seed {seed} must be an integer in [0, 2**63 - 1]")
    try:
        check_families(families)
    except FamilyError as exc:
        raise ValidationInputError(f"--families: {exc}") from None


def disturbance_gain(value: str | float | bool) -> float:
    """``off`` -> 0, ``on`` -> 1 (the paper's disturbance), or a gain in [0, 100]."""
    if isinstance(value, bool):
        return 1.0 if value else 0.0
    text = str(value).strip().lower()
    if text in ("off", "on"):
        return 1.0 if text == "on" else 0.0
    try:
        gain = float(text)
    except ValueError:
        gain = math.nan
    if not (math.isfinite(gain) and 0.0 <= gain <= 100.0):
        raise ValidationInputError(f"--disturbance {value!r} must be off, on or a gain in [0, 100]")
    return gain


def validate(
    *,
    policy: str | Path | None = None,
    controller_fmu: str | Path | None = None,
    run: str | Path | None = None,
    fmu: str | Path | None = None,
    scenarios: str = "random:200",
    disturbance: str | float = "off",
    actuation_delay: float = 0.0,
    sensor_latency: float = 0.0,
    families: Sequence[str] = (),
    order: str = "gauss-seidel",
    thresholds: Thresholds | None = None,
    report: str | Path | None = None,
    figures: bool = True,
    batch_size: int = 128,
    steps: int | None = None,
    seed: int = 0,
    progress: bool = False,
    backend: str | Backend | None = None,
    workers: int | None = None,
    chunk_episodes: int | None = None,
    step: float | None = None,
    pil: str | None = None,
    policy_dir: str | Path | None = None,
    pil_test_cflags: str = "",
) -> ValidationOutcome:
    """``backend`` (``local``, ``ray`` or a ``cdrloa.backend.Backend``) and/or ``workers``:
    the episodes run as chunks on that many worker processes (``workers`` alone: ``local``),
    each worker opening its own plants and policy; the outcome is the one-process run's
    episode for episode. Neither: this process runs them all (batches of ``batch_size``).

    ``steps``: control steps per episode; default the policy's ``episode_steps`` (the contract's
    episode length, its training horizon).

    ``step``: the co-simulation's communication step H (``--controller-fmu`` only; default
    the control interval), which must divide the control interval; the episodes are judged at
    the control instants.

    ``pil`` (``qemu-m4``) with ``policy_dir`` (an export folder): the exported C on the
    emulated Cortex-M4F is the controller (``validate.pil``); ``pil_test_cflags`` builds its
    image with a test hook (tests only).

    ``report``: the folder is checked and locked before any episode runs (``ReportFolder``:
    a file, an unwritable folder or one another validation holds is refused at once) and the
    report swapped in at the end; a validation killed midway leaves the previous report."""
    if report is not None and not isinstance(report, ReportFolder):
        arguments = dict(locals())
        _check_arguments(seed, families)  # bad input before the report folder is touched
        try:
            folder = ReportFolder(report)
            folder.__enter__()
        except ReportFolderError as exc:
            raise ValidationInputError(str(exc)) from None
        try:
            return validate(**{**arguments, "report": folder})
        finally:
            folder.__exit__(None, None, None)
    if pil is not None or policy_dir is not None:
        if pil is None or policy_dir is None:
            raise ValidationInputError("--pil TARGET and --policy-dir DIR go together")
        if any(x is not None for x in (policy, controller_fmu, run)):
            raise ValidationInputError("--pil replaces --policy, --controller-fmu and --run")
        _pil_metadata(pil, policy_dir)  # exit 2 before any work
    _check_arguments(seed, families)
    chosen = [x for x in (policy, controller_fmu, run, policy_dir) if x is not None]
    if len(chosen) != 1:
        raise ValidationInputError("give exactly one of --policy, --controller-fmu, --run")
    if order not in ORDERS:
        raise ValidationInputError(f"--order {order!r} must be one of {ORDERS}")
    if step is not None and controller_fmu is None:
        raise ValidationInputError(
            "--step is the co-simulation's communication step: use it with --controller-fmu"
        )
    thresholds = thresholds or Thresholds()
    plant_fmu = Path(fmu) if fmu is not None else fmu_builder.ensure_fmu()
    if not plant_fmu.is_file():
        raise ValidationInputError(f"--fmu {plant_fmu}: no such FMU")
    _check_vessel(plant_fmu)
    base = _nominal(disturbance, actuation_delay, sensor_latency, seed)
    if backend is not None or workers is not None:
        check_families(families)
        # a drawn set (random:, certified:) is checked now and drawn by the workers, each
        # its own chunks; a file or the paper scenario is read now
        scenario_list = parse_scenarios(scenarios, lazy=True)
        return _validate_on_backend(
            backend or "local",
            workers,
            policy=policy,
            controller_fmu=controller_fmu,
            run=run,
            plant_fmu=plant_fmu,
            scenarios=scenarios,
            scenario_list=scenario_list,
            base=base,
            families=families,
            order=order,
            thresholds=thresholds,
            report=report,
            figures=figures,
            batch_size=batch_size,
            steps=steps,
            progress=progress,
            chunk_episodes=chunk_episodes,
            step=step,
            pil=(pil, str(policy_dir), pil_test_cflags) if pil is not None else None,
        )
    runs = plan(parse_scenarios(scenarios), base, families)
    total = sum(len(r[2]) for r in runs)
    bar = _progress(total, progress)
    started = time.perf_counter()
    if controller_fmu is not None:
        runner, metadata, closer = _fmu_runner(
            Path(controller_fmu), plant_fmu, order, steps, bar, step
        )
        controller = f"Controller FMU {controller_fmu}"
    elif pil is not None:
        runner, metadata, closer = _pil_runner(
            pil, Path(policy_dir), plant_fmu, batch_size, steps, bar, pil_test_cflags
        )
        controller = f"PIL {pil}: the C of {policy_dir} on the emulated Cortex-M4F"
    else:
        if order != "gauss-seidel":
            raise ValidationInputError(
                "--order jacobi is a co-simulation coupling: use it with --controller-fmu"
            )
        loaded = onnx_policy(policy) if policy is not None else torch_policy(run)
        metadata = loaded.metadata
        _check_plant(metadata, plant_fmu)
        steps = metadata.episode_steps if steps is None else steps  # the contract's T_c
        loop = PolicyLoop(loaded.act, metadata, plant_fmu, batch_size=batch_size, steps=steps)

        def runner(scenarios, conditions):
            return loop.run(scenarios, conditions, progress=bar.update)

        closer = loop.close
        controller = f"{loaded.kind} policy {loaded.source}"
    try:
        results = validate_runs(
            runner, runs, metadata.control_interval, until_goal=metadata.ends_at_goal
        )
    finally:
        closer()
        bar.close()
    return _outcome(
        results,
        metadata,
        controller=controller,
        plant_fmu=plant_fmu,
        order=order,
        scenarios=scenarios,
        thresholds=thresholds,
        started=started,
        report=report,
        figures=figures,
        communication_step=_h(step, metadata) if controller_fmu is not None else None,
        pil=pil is not None,
    )


def _outcome(
    results,
    metadata,
    *,
    controller,
    plant_fmu,
    order,
    scenarios,
    thresholds,
    started,
    report,
    figures,
    communication_step=None,
    pil: bool = False,
    workers: int | None = None,
) -> ValidationOutcome:
    """The verdict on the nominal run, the report written if asked for."""
    info = ValidationInfo(
        controller=controller,
        plant_fmu=str(plant_fmu),
        coupling=order,
        scenarios=scenarios,
        policy=_policy_summary(metadata),
        thresholds=thresholds,
        failures=thresholds.failures(results[0].summary),
        seconds=time.perf_counter() - started,
        communication_step=communication_step,
        instructions=_instruction_stats(results) if pil else None,  # the target's cost
        workers=workers,
    )
    path = report.write(info, results, figures) if report is not None else None
    return ValidationOutcome(info, results, path)


def _policy_summary(m: PolicyMetadata) -> dict:
    return {
        "run": m.run_name,
        "obs_mode": m.obs_mode,
        "reward": m.reward,
        "control_interval_s": m.control_interval,
        "config_sha256": m.config_sha256[:12],
    }


def _check_plant(metadata: PolicyMetadata, plant_fmu: Path) -> None:
    """The policy's actuator range must fit the plant's inputs."""
    variables = _check_vessel(plant_fmu)
    for name, lo, hi in (
        ("tau_u", *metadata.thrust_range),
        ("tau_r", -metadata.rudder_moment, metadata.rudder_moment),
    ):
        var = variables[name]
        vmin = float(var.min) if var.min is not None else -math.inf
        vmax = float(var.max) if var.max is not None else math.inf
        if lo < vmin or hi > vmax:
            raise PolicyMetadataError(
                f"the policy commands {name} in [{lo:g}, {hi:g}] but {plant_fmu} accepts "
                f"[{vmin:g}, {vmax:g}]"
            )


def _check_vessel(plant_fmu: Path) -> dict:
    """``--fmu`` must be a vessel FMU (checked before scenarios are drawn); its variables."""
    from fmpy import read_model_description

    try:
        variables = {v.name: v for v in read_model_description(str(plant_fmu)).modelVariables}
    except Exception as exc:  # fmpy raises bare Exceptions for unreadable files
        raise ValidationInputError(f"--fmu {plant_fmu}: not a readable FMU ({exc})") from None
    missing = [n for n in ("x", "y", "psi", "u", "v", "r", "tau_u", "tau_r") if n not in variables]
    if missing:
        raise ValidationInputError(f"--fmu {plant_fmu} lacks the vessel variables {missing}")
    # a Controller.fmu or Sensors.fmu has some of these names too, with other causalities
    wrong = [
        f"{name} ({variables[name].causality}, not {causality})"
        for names, causality in (
            (("x", "y", "psi", "u", "v", "r"), "output"),
            (("tau_u", "tau_r"), "input"),
        )
        for name in names
        if variables[name].causality != causality
    ]
    if "disturbance_gain" not in variables:
        wrong.append("no disturbance_gain parameter")
    if wrong:
        raise ValidationInputError(
            f"--fmu {plant_fmu} is not a vessel FMU: {', '.join(wrong)} (the vessel is "
            "build/Vessel.fmu, `cdrloa build-fmu`)"
        )
    return variables


def open_fmu_loop(controller_fmu: Path, plant_fmu: Path):
    """Vessel.fmu + Sensors.fmu (built for the policy's observation) + Controller.fmu as one
    ``ClosedLoopSystem``; returns (system, metadata, close)."""
    import shutil
    import tempfile

    from ..cosim.master import ClosedLoopSystem
    from ..cosim.sensors_fmu import build_sensors_fmu
    from ..policy.metadata import read_controller_metadata

    if not controller_fmu.is_file():
        raise ValidationInputError(f"--controller-fmu {controller_fmu}: no such FMU")
    metadata = read_controller_metadata(controller_fmu)
    _check_plant(metadata, plant_fmu)
    workdir = Path(tempfile.mkdtemp(prefix="cdrloa-validate-"))
    try:
        sensors = build_sensors_fmu(workdir / "Sensors.fmu", metadata.observation_config())
        system = ClosedLoopSystem(plant_fmu, sensors, controller_fmu, metadata)
    except BaseException:
        shutil.rmtree(workdir, ignore_errors=True)
        raise

    def close() -> None:
        system.close()
        shutil.rmtree(workdir, ignore_errors=True)

    return system, metadata, close


def steps_per_interval(step: float | None, control_interval: float) -> int:
    """How many communication steps of ``step`` make one control interval (1 for None); exit 2
    when ``step`` does not divide it (the Controller FMU would then sample late)."""
    if step is None:
        return 1
    h = float(step)
    m = round(control_interval / h) if math.isfinite(h) and h > 0 else 0
    if m < 1 or not math.isclose(m * h, control_interval, rel_tol=1e-9, abs_tol=1e-12):
        raise ValidationInputError(
            f"--step {step:g} must divide the control interval {control_interval:g} s "
            f"(e.g. {control_interval / 5:g}, {control_interval / 2:g} or {control_interval:g})"
        )
    return m


def _h(step: float | None, metadata: PolicyMetadata) -> float:
    interval = metadata.control_interval
    return interval / steps_per_interval(step, interval)


def _fmu_runner(
    controller_fmu: Path, plant_fmu: Path, order: str, steps: int | None, bar, step=None
):
    system, metadata, close = open_fmu_loop(controller_fmu, plant_fmu)
    steps = metadata.episode_steps if steps is None else steps  # the contract's T_c
    try:
        every = steps_per_interval(step, metadata.control_interval)
    except BaseException:
        close()
        raise
    h = metadata.control_interval / every

    def runner(scenarios, conditions: Conditions, offset: int = 0):
        _check_fmu_conditions(conditions)
        traces = []
        for i, scenario in enumerate(scenarios):
            scenario = perturbed_start(scenario, conditions, offset + i)
            # ``steps`` control intervals of ``every`` communication steps, judged at the
            # control instants (where the Controller samples and the env would judge)
            trace = system.run_episode(
                scenario,
                disturbance_gain=conditions.disturbance_gain,
                steps=steps * every,
                h=h,
                order=order,
            )
            traces.append(trace.at_control_instants(every))
            if bar is not None:
                bar.update(1)
        return traces

    return runner, metadata, close


def _nominal(disturbance, actuation_delay, sensor_latency, seed: int) -> Conditions:
    """The nominal run's conditions; a delay or latency that LoopTiming refuses is bad input
    named by its option."""
    gain = disturbance_gain(disturbance)
    for option, value in (
        ("--actuation-delay", actuation_delay),
        ("--sensor-latency", sensor_latency),
    ):
        try:
            Conditions(**{option[2:].replace("-", "_"): value})
        except (ValueError, TypeError) as exc:
            raise ValidationInputError(f"{option} {value!r}: {exc}") from None
    return Conditions(
        disturbance_gain=gain,
        actuation_delay=actuation_delay,
        sensor_latency=sensor_latency,
        seed=seed,
    )


def _check_fmu_conditions(conditions: Conditions) -> None:
    if conditions.sensor_noise or conditions.timed:
        raise ValidationInputError(
            "sensor noise, actuation delay and sensor latency need a policy in the loop "
            "(--policy or --run), not a Controller FMU"
        )


def _pil_metadata(pil: str, policy_dir) -> PolicyMetadata:
    from .pil import PilSetupError
    from .pil_loop import check_pil

    try:
        return check_pil(pil, policy_dir)
    except PilSetupError as exc:
        raise ValidationInputError(str(exc)) from None


def _pil_runner(pil, policy_dir: Path, plant_fmu: Path, batch_size, steps, bar, cflags):
    """``pil_loop.pil_runner`` after the checks (the export folder, the plant), exit 2 on bad
    input."""
    from .pil import PilSetupError
    from .pil_loop import pil_runner

    metadata = _pil_metadata(pil, policy_dir)
    _check_plant(metadata, plant_fmu)
    steps = metadata.episode_steps if steps is None else steps  # the contract's T_c
    try:
        return pil_runner(policy_dir, metadata, plant_fmu, batch_size, steps, bar, cflags)
    except PilSetupError as exc:
        raise ValidationInputError(str(exc)) from None


def _instruction_stats(results) -> dict | None:
    from .pil import instruction_stats

    return instruction_stats([t for r in results for t in r.traces])


# --- on a backend: chunks of episodes as tasks ------------------------------------------------


@dataclass(frozen=True)
class LoopSpec:
    """What a worker needs to open its own closed loop (paths: FMUs and onnxruntime sessions
    do not pickle)."""

    kind: str  # "onnx" | "torch" | "fmu"
    source: str  # policy.onnx, a run directory or a Controller.fmu (absolute)
    plant_fmu: str
    batch_size: int
    steps: int
    order: str
    stamp: tuple = ()  # the files' sizes and mtimes: a worker reopens a loop on changed files
    step: float | None = None  # the co-simulation's communication step (None: the interval)
    pil_cflags: str = ""  # kind "pil": the image's test hook (tests only)


def _stamp(*paths: Path) -> tuple:
    out = []
    for path in paths:
        target = path / "policy.pt" if path.is_dir() else path
        if path.is_dir() and not target.exists():  # an export folder (--pil --policy-dir)
            target = path / "policy.onnx"
        stat = target.stat()
        out.append((str(target), stat.st_size, stat.st_mtime_ns))
    return tuple(out)


_WORKER_LOOP: list = []  # [(spec, runner, metadata, close)]: this worker process's open loop


def _worker_runner(spec: LoopSpec):
    """This process's loop for ``spec`` and its controller's metadata: opened on first use,
    kept for the next chunks."""
    if _WORKER_LOOP and _WORKER_LOOP[0][0] == spec:
        return _WORKER_LOOP[0][1:3]
    _close_worker_loop()
    plant_fmu = Path(spec.plant_fmu)
    if spec.kind == "pil":  # each worker builds its image and keeps its own QEMU
        runner, metadata, close = _pil_runner(
            "qemu-m4",
            Path(spec.source),
            plant_fmu,
            spec.batch_size,
            spec.steps,
            None,
            spec.pil_cflags,
        )
    elif spec.kind == "fmu":
        runner, metadata, close = _fmu_runner(
            Path(spec.source), plant_fmu, spec.order, spec.steps, None, spec.step
        )
    else:
        loaded = onnx_policy(spec.source) if spec.kind == "onnx" else torch_policy(spec.source)
        metadata = loaded.metadata
        loop = PolicyLoop(
            loaded.act, metadata, plant_fmu, batch_size=spec.batch_size, steps=spec.steps
        )

        def runner(scenarios, conditions, offset=0):
            return loop.run(scenarios, conditions, offset=offset)

        close = loop.close
    _WORKER_LOOP.append((spec, runner, metadata, close))
    return runner, metadata


def _close_worker_loop() -> None:
    while _WORKER_LOOP:
        _WORKER_LOOP.pop()[3]()


at_worker_exit(_close_worker_loop)  # a local worker's stop, else this process's exit


def open_loop(spec: LoopSpec) -> None:
    """A worker's first task: open its loop (policy session, plants' FMU) for ``spec``."""
    _worker_runner(spec)


def run_chunk(spec: LoopSpec, scenarios: Sequence, conditions: Conditions, offset: int):
    """A worker's task: the episodes ``offset ...`` of one run (their noise seeded by their
    index in the run, as in a one-process run), packed for the way back (``unpack``), their
    metrics (measured here, so the caller only merges), and the scenarios if this worker drew
    them (a ``DrawnSet``; else None: the caller has them)."""
    drawn = list(scenarios) if isinstance(scenarios, DrawnSet) else None
    scenarios = drawn if drawn is not None else scenarios
    runner, metadata = _worker_runner(spec)
    traces = runner(scenarios, conditions, offset)
    episodes = measure_episodes(
        traces, scenarios, metadata.control_interval, until_goal=metadata.ends_at_goal
    )
    return pack(traces), episodes, drawn


# the per-step arrays of a trace: its fields but the coupling order, in field order
_TRACE_ARRAYS = tuple(f.name for f in fields(EpisodeTrace) if f.name != "order")


@dataclass
class PackedTraces:
    """Traces of one shape as one array per field (``arrays[name][i]`` is trace i's; a field
    that is None in every trace is left out): one buffer each to pickle instead of eight small
    objects per episode."""

    arrays: dict
    orders: list


def _shape(trace: EpisodeTrace, name: str):
    value = getattr(trace, name)
    return None if value is None else value.shape


def pack(traces: list) -> PackedTraces | list:
    """``traces`` as a ``PackedTraces``, or as they are if their shapes differ."""
    if not traces:
        return traces
    shapes = [_shape(traces[0], name) for name in _TRACE_ARRAYS]
    if any([_shape(t, name) for name in _TRACE_ARRAYS] != shapes for t in traces):
        return traces
    arrays = {
        name: np.stack([getattr(t, name) for t in traces])
        for name, shape in zip(_TRACE_ARRAYS, shapes, strict=True)
        if shape is not None
    }
    return PackedTraces(arrays, [t.order for t in traces])


def unpack(traces: PackedTraces | list) -> list:
    """The traces of ``pack``: equal field for field (views into the packed arrays, as the
    traces of a batch in one process are views into the batch's arrays)."""
    if not isinstance(traces, PackedTraces):
        return traces
    out = []
    for i, order in enumerate(traces.orders):
        values = {name: a[i] for name, a in traces.arrays.items()}
        out.append(EpisodeTrace(**values, order=order))
    return out


def chunks(runs, size: int) -> list[tuple[int, int, Sequence]]:
    """(run index, offset, scenarios) pieces of at most ``size`` episodes, run by run (a
    ``DrawnSet``'s pieces are ``DrawnSet``s: drawn where they run)."""
    return [
        (r, first, run[2][first : first + size])
        for r, run in enumerate(runs)
        for first in range(0, len(run[2]), size)
    ]


def chunk_size(total: int, parallel: int, batch_size: int, requested: int | None) -> int:
    """Episodes per task: about four tasks per worker (so the workers finish together), a
    multiple of ``batch_size`` (so every batch holds the lanes of the one-process run)."""
    size = requested if requested is not None else math.ceil(total / (4 * max(1, parallel)))
    if size < 1:
        raise ValidationInputError(f"chunk_episodes = {requested} must be >= 1")
    return batch_size * math.ceil(size / batch_size)


def capped_workers(workers: int | None, runs, batch: int, requested: int | None) -> int | None:
    """``--workers`` for a local backend, capped by the chunks there will be and by the cpus
    (``--workers 1000`` on 4 episodes started 1000 processes: issue 27 item 8)."""
    if workers is None:
        return None
    if workers < 1:
        raise ValidationInputError(f"--workers {workers} must be at least 1")
    total = sum(len(r[2]) for r in runs)
    pieces = len(chunks(runs, chunk_size(total, workers, batch, requested))) if total else 1
    return max(1, min(workers, pieces, os.cpu_count() or 1))


def _validate_on_backend(
    backend: str | Backend,
    workers: int | None,
    *,
    policy,
    controller_fmu,
    run,
    plant_fmu: Path,
    scenarios: str,
    scenario_list: Sequence,
    base: Conditions,
    families: Sequence[str],
    order: str,
    thresholds: Thresholds,
    report,
    figures: bool,
    batch_size: int,
    steps: int | None,
    progress: bool,
    chunk_episodes: int | None,
    step: float | None = None,
    pil: tuple | None = None,
) -> ValidationOutcome:
    """The workers start and open their loops (``open_loop``, one task each); then the chunks
    run on them, each worker drawing the scenarios of its chunks of a ``DrawnSet``."""
    # this machine's processes: no more than there is work and there are cpus
    if isinstance(backend, str) and backend == "local":
        lazy_runs = plan(scenario_list, base, families, lazy=True)
        batch = 1 if controller_fmu is not None else batch_size
        workers = capped_workers(workers, lazy_runs, max(1, batch), chunk_episodes)
    with using_backend(backend, workers, preload=WORKER_PRELOAD) as backend:
        started = time.perf_counter()
        if controller_fmu is not None:  # metadata and checks here; the loops in the workers
            from ..policy.metadata import read_controller_metadata

            source = Path(controller_fmu)
            if not source.is_file():
                raise ValidationInputError(f"--controller-fmu {source}: no such FMU")
            metadata = read_controller_metadata(source)
            _check_plant(metadata, plant_fmu)
            steps_per_interval(step, metadata.control_interval)  # exit 2 before any work
            kind, controller, batch = "fmu", f"Controller FMU {controller_fmu}", 1
        elif pil is not None:
            metadata = _pil_metadata(pil[0], pil[1])
            _check_plant(metadata, plant_fmu)
            source = Path(pil[1])
            kind, batch = "pil", None
            controller = f"PIL {pil[0]}: the C of {pil[1]} on the emulated Cortex-M4F"
        else:
            if order != "gauss-seidel":
                raise ValidationInputError(
                    "--order jacobi is a co-simulation coupling: use it with --controller-fmu"
                )
            loaded = onnx_policy(policy) if policy is not None else torch_policy(run)
            metadata, source = loaded.metadata, loaded.source
            _check_plant(metadata, plant_fmu)
            kind, controller, batch = loaded.kind, f"{loaded.kind} policy {loaded.source}", None
            del loaded
            if batch_size < 1:
                raise ValueError(f"batch_size = {batch_size} must be >= 1")
        source, plant = Path(source).resolve(), plant_fmu.resolve()
        steps = metadata.episode_steps if steps is None else steps  # the contract's T_c
        spec = LoopSpec(
            kind,
            str(source),
            str(plant),
            batch_size,
            steps,
            order,
            _stamp(source, plant),
            step,
            pil[2] if pil is not None else "",
        )
        parallel = backend.workers or getattr(backend, "cluster_cpus", 1)
        # not waited for: a worker that is up takes a chunk at once; a loop that cannot open
        # fails its chunks with the same error
        for _ in range(parallel):
            backend.submit(open_loop, spec)
        runs = plan(scenario_list, base, families, lazy=True)
        if kind == "fmu":
            for run_ in runs:
                _check_fmu_conditions(run_[3])
        total = sum(len(r[2]) for r in runs)
        pieces = chunks(runs, chunk_size(total, parallel, batch or batch_size, chunk_episodes))
        bar = _progress(total, progress)
        try:
            done = backend.map(
                run_chunk,
                [spec] * len(pieces),
                [p[2] for p in pieces],
                [runs[p[0]][3] for p in pieces],
                [p[1] for p in pieces],
                on_result=lambda i, _: bar.update(len(pieces[i][2])),
            )
        finally:
            bar.close()
    traces: list[list] = [[] for _ in runs]
    episodes: list[list] = [[] for _ in runs]
    drawn: list[list] = [[] for _ in runs]  # the scenarios of each DrawnSet run, as drawn
    for (r, _, _), (packed, measured, scenarios_drawn) in zip(pieces, done, strict=True):
        traces[r] += unpack(packed)
        episodes[r] += measured
        drawn[r] += scenarios_drawn or []
    runs = [
        (f, label, drawn[r] if isinstance(s, DrawnSet) else s, c)
        for r, (f, label, s, c) in enumerate(runs)
    ]
    results = [run_result(run, traces[r], episodes[r]) for r, run in enumerate(runs)]
    return _outcome(
        results,
        metadata,
        controller=controller,
        plant_fmu=plant_fmu,
        order=order,
        scenarios=scenarios,
        thresholds=thresholds,
        started=started,
        report=report,
        figures=figures,
        communication_step=_h(step, metadata) if controller_fmu is not None else None,
        pil=pil is not None,
        workers=parallel,
    )


def _progress(total: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, unit="episode", desc="validate", disable=not enabled, leave=False)


__all__ = ["ValidationInputError", "ValidationOutcome", "disturbance_gain", "validate"]
