"""A sweep's summary: the configurations ranked (``rank``), ``trials.csv``, ``summary.csv``,
``summary.md``, ``summary.png`` and ``errors/`` (``write_summary``)."""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ...util.atomic import atomic_open, remove_stale_temp_files, write_text_atomic
from ...util.stats import iqm, median
from .spec import RESULT_KEYS, Sweep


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
        rows.append(
            {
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
                if ok
                else math.nan,
                "validation_success": float(np.mean(validation)) if validation else math.nan,
                "validation_per_seed": validation,
            }
        )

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


def _summary_cell(row: dict, key: str, fmt: str) -> str:
    """A cell of summary.md: a reliable-success median or IQM past the budget (more than half
    the seeds never got there) is said as "never (> BUDGET)", not as the budget + 1 it counts
    as."""
    value = row[key]
    if key in ("reliable_success_median", "reliable_success_iqm") and value > row["budget"]:
        return f"never (> {row['budget']})"
    return _cell(fmt, value)


def _short(value: Any) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def write_summary(out: Path, sweep: Sweep, results: list[dict]) -> list[dict]:
    """trials.csv, summary.md, summary.csv, summary.png and errors/ (see the module doc)."""
    out = Path(out)
    remove_stale_temp_files(out)
    ranking = rank(sweep, results)
    columns = [
        c for c in SUMMARY_COLUMNS if sweep.validation is not None or c[0] != "validation_success"
    ]
    # per trial
    buffer = io.StringIO()
    fields = [
        "trial",
        "configuration",
        "seed",
        *sweep.swept,
        *(k for k in RESULT_KEYS if k != "traceback"),
    ]
    writer = csv.DictWriter(buffer, fieldnames=fields, lineterminator="\n")
    writer.writeheader()
    for t, r in zip(sweep.trials, results, strict=True):
        writer.writerow(
            {
                "trial": t.id,
                "configuration": f"c{t.index:03d}",
                "seed": t.seed,
                **{k: _csv_value(t.params[k]) for k in sweep.swept},
                **{k: r[k] for k in RESULT_KEYS if k != "traceback"},
            }
        )
    write_text_atomic(out / "trials.csv", buffer.getvalue())
    # per configuration, ranked
    buffer = io.StringIO()
    keys = [k for k, _, _ in columns]
    writer = csv.DictWriter(buffer, fieldnames=keys, lineterminator="\n")
    writer.writeheader()
    for row in ranking:
        writer.writerow({k: _csv_value(row[k]) for k in keys})
    write_text_atomic(out / "summary.csv", buffer.getvalue())
    by = (
        "mean closed-loop validation success on " + sweep.validation.scenarios
        if sweep.validation
        else "the median episode of reliable success"
    )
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
        lines.append("| " + " | ".join(_summary_cell(row, k, f) for k, _, f in columns) + " |")
    failed = [(t, r) for t, r in zip(sweep.trials, results, strict=True) if r["status"] != "ok"]
    errors = out / "errors"
    if failed:
        errors.mkdir(exist_ok=True)
        lines += ["", f"## Failed trials ({len(failed)} of {len(sweep.trials)})", ""]
        for t, r in failed:
            swept = {k: t.params[k] for k in sweep.swept}
            lines.append(
                f"- `{t.id}` ({_cell('{}', swept)}): {r['error']} (traceback: `errors/{t.id}.txt`)"
            )
            write_text_atomic(errors / f"{t.id}.txt", (r.get("traceback") or r["error"]) + "\n")
    lines += [
        "",
        "Files: `trials.csv` (every trial), `summary.csv` (this table), "
        "`summary.png`, `trials/<trial>/` (the run directories).",
    ]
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
            ax.annotate(
                f"{r['failed']} failed",
                (0, yi),
                xytext=(3, 0),
                va="center",
                textcoords="offset points",
                color="tab:red",
                fontsize=7,
            )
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
