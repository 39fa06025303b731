"""The validation report: ``report.md`` (what a reviewer reads), ``summary.json`` (what a
machine reads), ``episodes.csv`` (one row per episode) and figures, all written atomically."""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ..util.atomic import write_text_atomic
from .runner import RunResult, Thresholds


@dataclass
class ValidationInfo:
    controller: str  # e.g. "onnx policy.onnx"
    plant_fmu: str
    coupling: str  # "gauss-seidel" | "jacobi"
    scenarios: str  # the --scenarios spec
    policy: dict  # metadata highlights: run, obs mode, config hash, ...
    thresholds: Thresholds
    failures: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def passed(self) -> bool:
        return not self.failures


def summary_dict(info: ValidationInfo, results: list[RunResult]) -> dict:
    return {
        "format": "cdrloa.validation/1",
        "controller": info.controller,
        "plant_fmu": info.plant_fmu,
        "coupling": info.coupling,
        "scenarios": info.scenarios,
        "policy": info.policy,
        "thresholds": asdict(info.thresholds),
        "verdict": "pass" if info.passed else "fail",
        "failures": info.failures,
        "seconds": info.seconds,
        "runs": [
            {
                "family": r.family,
                "label": r.label,
                "conditions": r.conditions.describe(),
                **_finite(r.summary),
            }
            for r in results
        ],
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


def episodes_csv(results: list[RunResult]) -> str:
    buffer = io.StringIO()
    writer = None
    for r in results:
        for e in r.episodes:
            row = {"family": r.family, "run": r.label, "coupling": r.traces[0].order, **e.row()}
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
    return "thresholds on the nominal run: " + ", ".join(parts) if parts else "no thresholds set"


def report_markdown(info: ValidationInfo, results: list[RunResult], figures: dict) -> str:
    verdict = "PASS" if info.passed else "FAIL: " + "; ".join(info.failures)
    lines = [
        "# Closed-loop validation",
        "",
        f"**Verdict: {verdict}** ({_thresholds_text(info.thresholds)})",
        "",
        f"- controller: {info.controller}",
        "- policy: " + ", ".join(f"{k} {v}" for k, v in info.policy.items()),
        f"- plant: {info.plant_fmu}",
        f"- coupling: {info.coupling} (plant state → sensors → controller → plant doStep at "
        "every communication point)"
        if info.coupling == "gauss-seidel"
        else f"- coupling: {info.coupling} (every FMU steps on the previous outputs: one sample of "
        "delay per hop)",
        f"- scenarios: {info.scenarios}; {sum(len(r.episodes) for r in results)} episodes in "
        f"{info.seconds:.1f} s",
        "",
        "Rates with Wilson 95 % intervals; medians of time and path over successful episodes.",
        "",
        "| family | run | conditions | episodes | success | collision | timeout | time to goal s "
        "| path m | min clearance m (median / worst) | terminal speed m/s | drift share |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        s = r.summary
        lines.append(
            f"| {r.family} | {r.label} | {r.conditions.describe()} | {s['episodes']} | "
            f"{_pct(s['success'])} | {_pct(s['collision'])} | {_pct(s['timeout'])} | "
            f"{_num(s['median_time_to_goal_s'], 1)} | {_num(s['median_path_length_m'], 1)} | "
            f"{_num(s['median_min_clearance_m'])} / {_num(s['worst_min_clearance_m'])} | "
            f"{_num(s['median_terminal_speed'])} | {_num(s['mean_drift_share'])} |"
        )
    if figures:
        lines += ["", "## Figures", ""]
        for title, path in figures.items():
            lines += [f"### {title}", "", f"![{title}]({Path(path).name})", ""]
    lines += ["", "Files: `summary.json`, `episodes.csv` (one row per episode)."]
    return "\n".join(lines) + "\n"


def write_report(out: Path, info: ValidationInfo, results: list[RunResult], figures=True) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    drawn = {}
    if figures:
        from .figures import write_figures  # matplotlib, only when figures are wanted

        drawn = write_figures(out, results)
    write_text_atomic(
        out / "summary.json", json.dumps(summary_dict(info, results), indent=2) + "\n"
    )
    write_text_atomic(out / "episodes.csv", episodes_csv(results))
    return write_text_atomic(out / "report.md", report_markdown(info, results, drawn))
