"""The validation report: ``report.md`` (what a reviewer reads), ``summary.json`` (what a
machine reads), ``episodes.csv`` (one row per episode) and figures.

The report folder (``--report DIR``) is one validation's, whole or visibly not:

- ``ReportFolder`` opens it *before* the run: an existing path that is not a folder, a folder
  that cannot be written, or one that another validation holds is refused then (the lock is
  ``cdrloa.training.rundir.lock_run_dir``'s: ``fcntl.flock`` on ``DIR/.lock``, held for the
  whole run, released by the kernel when its holder dies), and what killed writers left
  behind (``atomic_open`` temp files, staging folders of dead processes) is removed;
- the new report is written into a staging folder inside it (``.report-<pid>.partial``), then
  swapped in: the old ``report.md`` and ``summary.json`` go first (so a folder caught in the
  middle does not look complete), then the old report's other files (the ones its
  ``summary.json`` lists under ``files``, or the validator's file names), then the new files
  move in with ``report.md`` last. A validation killed during its run leaves the previous
  report as it was; one killed during the swap leaves no ``report.md``. Files the validator did
  not write are never touched.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ..util.atomic import fsync_directory, pid_alive, remove_stale_temp_files, write_text_atomic
from .metrics import counted
from .runner import RunResult, Thresholds

FORMAT = "cdrloa.validation/2"
REPORT_FILES = ("report.md", "summary.json", "episodes.csv")
STAGING_PREFIX = ".report-"
STAGING_SUFFIX = ".partial"


class ReportFolderError(ValueError):
    """``--report`` cannot be used: not a folder, not writable, or held by another validation."""


@dataclass
class ValidationInfo:
    controller: str  # e.g. "onnx policy policy.onnx"
    plant_fmu: str
    coupling: str  # "gauss-seidel" | "jacobi"
    scenarios: str  # the --scenarios spec
    policy: dict  # metadata highlights: run, obs mode, config hash, ...
    thresholds: Thresholds
    failures: list[str] = field(default_factory=list)
    seconds: float = 0.0
    # co-simulation: the communication step H [s] (None: the policy in the loop, which steps
    # the plant once per control interval)
    communication_step: float | None = None
    instructions: dict | None = None  # processor-in-the-loop: pil.instruction_stats
    workers: int | None = None  # worker processes that ran the episodes (None: this one)

    @property
    def judged(self) -> bool:
        return self.thresholds.min_success is not None or self.thresholds.max_collision is not None

    @property
    def passed(self) -> bool:
        """No threshold failed (also when none was set: nothing to fail, see ``verdict``)."""
        return not self.failures

    @property
    def verdict(self) -> str:
        if not self.judged:
            return "not judged"
        return "pass" if self.passed else "fail"


def run_timing(info: ValidationInfo, run: RunResult) -> tuple[float, float]:
    """The run's (actuation delay, sensor latency) in s: its conditions', plus the co-simulation
    step H of each under Jacobi coupling (Controller -> Vessel and pose -> Sensors -> Controller
    each lag one step: ``cdrloa.cosim.master``)."""
    extra = info.communication_step if info.coupling == "jacobi" else 0.0
    extra = extra or 0.0
    return run.conditions.actuation_delay + extra, run.conditions.sensor_latency + extra


def summary_dict(info: ValidationInfo, results: list[RunResult], files=()) -> dict:
    runs = []
    for r in results:
        delay, latency = run_timing(info, r)
        runs.append(
            {
                "family": r.family,
                "label": r.label,
                "conditions": r.conditions.describe(),
                "actuation_delay_s": delay,
                "sensor_latency_s": latency,
                **_finite(r.summary),
            }
        )
    return {
        "format": FORMAT,
        "controller": info.controller,
        "plant_fmu": info.plant_fmu,
        "coupling": info.coupling,
        "communication_step_s": info.communication_step,
        "scenarios": info.scenarios,
        "policy": info.policy,
        "thresholds": asdict(info.thresholds),
        "verdict": info.verdict,
        "failures": info.failures,
        "seconds": info.seconds,
        "workers": info.workers,
        "instructions_per_step": _finite(info.instructions),
        "metrics_note": "a collision episode's metrics stop at its first contact",
        "runs": runs,
        "files": sorted(files),
    }


def _finite(value):
    """JSON has no NaN/inf: write them as null."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def episodes_csv(info: ValidationInfo, results: list[RunResult]) -> str:
    buffer = io.StringIO()
    writer = None
    for r in results:
        delay, latency = run_timing(info, r)
        for e in r.episodes:
            row = {
                "family": r.family,
                "run": r.label,
                "coupling": r.traces[0].order,
                "actuation_delay_s": delay,
                "sensor_latency_s": latency,
                **e.row(),
            }
            if writer is None:
                writer = csv.DictWriter(buffer, fieldnames=list(row), lineterminator="\n")
                writer.writeheader()
            writer.writerow(row)
    return buffer.getvalue()


def _pct(rate: dict) -> str:
    lo, hi = rate["ci95"]
    return f"{100 * rate['rate']:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]"


def _num(x: float, digits: int = 2) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def _thresholds_text(t: Thresholds) -> str:
    parts = [
        f"{label} {value:g}"
        for label, value in (("min success", t.min_success), ("max collision", t.max_collision))
        if value is not None
    ]
    if not parts:
        return "no thresholds: not judged; --min-success / --max-collision make it a gate"
    return "thresholds on the nominal run: " + ", ".join(parts)


def verdict_text(info: ValidationInfo) -> str:
    if not info.judged:
        return "NOT JUDGED"
    return "PASS" if info.passed else "FAIL: " + "; ".join(info.failures)


def _coupling_text(info: ValidationInfo) -> str:
    if info.coupling == "gauss-seidel":
        return (
            f"- coupling: {info.coupling} (plant state → sensors → controller → plant doStep at "
            "every communication point)"
        )
    h = info.communication_step
    return (
        f"- coupling: {info.coupling} at a communication step of {h:g} s (every FMU steps on "
        f"the previous outputs: the commands act {h:g} s late and the pose sensors lag {h:g} s; "
        "judged at the control instants)"
    )


def _instructions_text(stats: dict) -> list[str]:
    ms = stats["estimate_ms"]
    return [
        "",
        "## Cost on the target",
        "",
        f"Instructions per control step (`cdrloa_policy_step` on the emulated Cortex-M4F, QEMU "
        f"`-icount shift=0`, resolution {stats['resolution']}; {stats['steps']:,} steps): "
        f"min {stats['min']:,}, median {stats['median']:,.0f}, max {stats['max']:,}.",
        "",
        f"At {stats['clock_hz'] / 1e6:g} MHz, one instruction per cycle: "
        f"{ms['min']:.2f} / {ms['median']:.2f} / {ms['max']:.2f} ms — an **estimate** and a "
        "lower bound: QEMU counts instructions and is not cycle-accurate.",
    ]


def report_markdown(info: ValidationInfo, results: list[RunResult], figures: dict) -> str:
    lines = [
        "# Closed-loop validation",
        "",
        f"**Verdict: {verdict_text(info)}** ({_thresholds_text(info.thresholds)})",
        "",
        f"- controller: {info.controller}",
        "- policy: " + ", ".join(f"{k} {v}" for k, v in info.policy.items()),
        f"- plant: {info.plant_fmu}",
        _coupling_text(info),
        f"- scenarios: {info.scenarios}; "
        f"{counted(sum(len(r.episodes) for r in results), 'episode')} in {info.seconds:.1f} s",
        "",
        "Rates with Wilson 95 % intervals; medians of time and path over successful episodes; "
        "a collision episode's metrics stop at its first contact. Delay: from a control "
        "instant until its command acts; latency: how late the pose sensors see the vessel.",
        "",
        "| family | run | conditions | delay / latency s | episodes | success | collision | "
        "timeout | time to goal s | path m | min clearance m (median / worst) | "
        "terminal speed m/s | drift share |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        s = r.summary
        delay, latency = run_timing(info, r)
        lines.append(
            f"| {r.family} | {r.label} | {r.conditions.describe()} | {delay:g} / {latency:g} | "
            f"{s['episodes']} | {_pct(s['success'])} | {_pct(s['collision'])} | "
            f"{_pct(s['timeout'])} | {_num(s['median_time_to_goal_s'], 1)} | "
            f"{_num(s['median_path_length_m'], 1)} | "
            f"{_num(s['median_min_clearance_m'])} / {_num(s['worst_min_clearance_m'])} | "
            f"{_num(s['median_terminal_speed'])} | {_num(s['mean_drift_share'])} |"
        )
    if info.instructions:
        lines += _instructions_text(info.instructions)
    if figures:
        lines += ["", "## Figures", ""]
        for title, path in figures.items():
            lines += [f"### {title}", "", f"![{title}]({Path(path).name})", ""]
    lines += ["", "Files: `summary.json`, `episodes.csv` (one row per episode)."]
    return "\n".join(lines) + "\n"


# --- the report folder ------------------------------------------------------------------------


def _staging_pid(name: str) -> int | None:
    if not (name.startswith(STAGING_PREFIX) and name.endswith(STAGING_SUFFIX)):
        return None
    middle = name[len(STAGING_PREFIX) : -len(STAGING_SUFFIX)]
    return int(middle) if middle.isdigit() else None


class ReportFolder:
    """``--report DIR`` for one validation: checked, locked and cleaned when entered (before
    the run), written by ``write``; the lock is released on exit."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._lock = None

    def __enter__(self) -> ReportFolder:
        from ..training.rundir import RunDirectoryError, RunLockedError, lock_run_dir

        path = self.path
        if path.exists() and not path.is_dir():
            raise ReportFolderError(f"--report {path} exists and is not a folder")
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ReportFolderError(
                f"--report {path}: cannot create the folder ({exc.strerror})"
            ) from None
        self._lock = lock_run_dir(path, role="validation", hint="use another --report")
        try:
            self._lock.__enter__()
        except RunLockedError as exc:  # names the holder's pid
            self._lock = None
            raise ReportFolderError(f"--report {exc}") from None
        except OSError as exc:
            self._lock = None
            raise ReportFolderError(f"--report {path} is not writable ({exc.strerror})") from None
        except RunDirectoryError as exc:  # a .lock that cannot be opened or is a link
            self._lock = None
            raise ReportFolderError(f"--report {path} is not writable: {exc}") from None
        try:
            self._probe()
            self._clean()
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def _probe(self) -> None:
        probe = self.path / f".write-probe-{os.getpid()}"
        try:
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as exc:
            raise ReportFolderError(
                f"--report {self.path} is not writable ({exc.strerror})"
            ) from None

    def _clean(self) -> None:
        """What killed writers left: atomic temp files and staging folders of dead pids."""
        remove_stale_temp_files(self.path)
        for entry in self.path.iterdir():
            pid = _staging_pid(entry.name)
            if pid is not None and pid != os.getpid() and not pid_alive(pid) and entry.is_dir():
                shutil.rmtree(entry, ignore_errors=True)

    def __exit__(self, *exc) -> None:
        lock, self._lock = self._lock, None
        if lock is not None:
            lock.__exit__(None, None, None)

    def write(self, info: ValidationInfo, results: list[RunResult], figures: bool = True) -> Path:
        """Writes the report into a staging folder, then swaps it in; returns report.md."""
        staging = self.path / f"{STAGING_PREFIX}{os.getpid()}{STAGING_SUFFIX}"
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir()
        try:
            drawn = {}
            if figures:
                from .figures import write_figures  # matplotlib, only when figures are wanted

                drawn = write_figures(staging, results)
            files = [*REPORT_FILES, *(Path(p).name for p in drawn.values())]
            write_text_atomic(
                staging / "summary.json",
                json.dumps(summary_dict(info, results, files), indent=2) + "\n",
            )
            write_text_atomic(staging / "episodes.csv", episodes_csv(info, results))
            write_text_atomic(staging / "report.md", report_markdown(info, results, drawn))
            self._swap(staging, files)
        finally:
            shutil.rmtree(staging, ignore_errors=True)
        return self.path / "report.md"

    def _swap(self, staging: Path, files: list[str]) -> None:
        out = self.path
        old = set(_old_files(out))
        for name in ("report.md", "summary.json"):  # the old report stops looking complete
            (out / name).unlink(missing_ok=True)
        for name in sorted(old - set(files)):
            (out / name).unlink(missing_ok=True)
        fsync_directory(out)
        last = ("summary.json", "report.md")
        for name in [*(f for f in files if f not in last), *last]:
            os.replace(staging / name, out / name)
        fsync_directory(out)


def _old_files(out: Path) -> list[str]:
    """The files of the report in ``out``: its summary.json's ``files`` (plain names only),
    or, for a report without the list, the validator's own file names."""
    from .figures import FIGURES

    try:
        listed = json.loads((out / "summary.json").read_text())["files"]
        if isinstance(listed, list) and all(isinstance(n, str) for n in listed):
            return [n for n in listed if n and Path(n).name == n and not n.startswith(".")]
    except (OSError, ValueError, KeyError, TypeError):
        pass
    return [*REPORT_FILES, *FIGURES.values()]


def write_report(out: Path, info: ValidationInfo, results: list[RunResult], figures=True) -> Path:
    """The report in ``out`` (a ``ReportFolder`` opened and closed around the write)."""
    with ReportFolder(out) as folder:
        return folder.write(info, results, figures)
