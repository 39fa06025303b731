"""The validation report's figures, in the paper's visual language (``cdrloa.env.render``).

``write_figures(out, results)`` writes, in this order (keys of the returned dict):

1. ``trajectories.png``: one small panel per episode of the nominal run, failures first;
2. ``family_failures.png``: the failing episodes (collisions, then timeouts) of the robustness
   families' runs, a few of every run that has any, each panel naming its run;
3. ``success_collision.png``: success and collision rate of every run with Wilson 95 % bars;
4. ``min_clearance.png``: histogram of the per-episode minimum clearance;
5. ``worst_controls.png``: tau_u, tau_r and the action of the closest-call episodes.

A figure with nothing to show (no runs, no episodes, no finite clearance) is skipped, not
drawn empty. Like ``cdrloa.env.render`` this uses only ``Figure`` + ``FigureCanvasAgg`` (no pyplot,
no backend switch), so it is headless-safe and leaves no figure registered anywhere; every file
is written atomically.
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from ..cosim.trace import EpisodeTrace
from ..env.observation import ACTIONS
from ..env.render import COLORS, draw_episode, plot_controls
from ..util.atomic import atomic_open
from .metrics import EpisodeMetrics, aggregate, counted
from .runner import RunResult

__all__ = [
    "FIGURES",
    "OUTCOME_COLORS",
    "family_failures",
    "finite_clearances",
    "outcome",
    "trajectory_order",
    "worst_episodes",
    "write_figures",
]

# title -> file name, in display order
FIGURES = {
    "Trajectories (failures first)": "trajectories.png",
    "Failures in the robustness families": "family_failures.png",
    "Success and collision by family": "success_collision.png",
    "Minimum clearance": "min_clearance.png",
    "Controls of the worst episodes": "worst_controls.png",
}
# Not the obstacle red, so a path that ends in a collision disc stays visible against it.
OUTCOME_COLORS = {"collision": "#c51b7d", "timeout": "#ff7f0e", "success": "#2ca02c"}
_RANK = {"collision": 0, "timeout": 1, "success": 2}
DPI = 110


# --------------------------------------------------------------------------- selection


def outcome(episode: EpisodeMetrics) -> str:
    """The outcome class: "collision", "timeout" or "success"."""
    if episode.collision:
        return "collision"
    return "success" if episode.success else "timeout"


def _clearance_key(value: float) -> float:
    return math.inf if math.isnan(value) else value


def trajectory_order(episodes: Sequence[EpisodeMetrics]) -> list[int]:
    """Episode indices, collisions first, then timeouts, then successes.

    Within a group the most instructive come first: collisions and successes by minimum
    clearance (deepest / closest first), timeouts by final distance to the goal (farthest
    first); ties keep the run's order."""

    def key(i: int):
        e = episodes[i]
        kind = outcome(e)
        if kind == "timeout":
            severity = -_clearance_key(e.final_distance)
        else:
            severity = _clearance_key(e.min_clearance)
        return (_RANK[kind], severity, i)

    return sorted(range(len(episodes)), key=key)


def worst_episodes(episodes: Sequence[EpisodeMetrics], n: int) -> list[int]:
    """Indices of the ``n`` episodes with the smallest minimum clearance (ties: failures, then
    run order). Episodes with no obstacles (clearance +inf) come last."""
    order = sorted(
        range(len(episodes)),
        key=lambda i: (_clearance_key(episodes[i].min_clearance), _RANK[outcome(episodes[i])], i),
    )
    return order[: max(0, n)]


def finite_clearances(episodes: Sequence[EpisodeMetrics]) -> tuple[np.ndarray, int]:
    """(the finite per-episode minimum clearances, how many were skipped as non-finite: +inf
    for a scenario without obstacles)."""
    values = np.array([e.min_clearance for e in episodes], dtype=float)
    finite = values[np.isfinite(values)]
    return finite, len(values) - len(finite)


# --------------------------------------------------------------------------- entry point


def write_figures(
    out: Path,
    results: list[RunResult],
    *,
    max_trajectories: int = 24,
    worst: int = 4,
    control_interval: float = 0.5,
) -> dict[str, Path]:
    """Write the report figures into ``out``; returns {title: path} in display order (see
    ``FIGURES``), leaving out the figures there is nothing to draw for. ``results[0]`` is the
    nominal run; ``control_interval`` is h in t = k h of the control plot."""
    if not (math.isfinite(control_interval) and control_interval > 0):
        raise ValueError(f"control_interval = {control_interval!r} must be finite and > 0")
    out = Path(out)
    written: dict[str, Path] = {}
    if not results:
        return written
    nominal = results[0]
    drawers = {
        "Trajectories (failures first)": lambda: _trajectories(nominal, max_trajectories),
        "Failures in the robustness families": lambda: _family_failures(
            results[1:], max_trajectories
        ),
        "Success and collision by family": lambda: _rates(results),
        "Minimum clearance": lambda: _clearance(results),
        "Controls of the worst episodes": lambda: _controls(nominal, worst, control_interval),
    }
    for title, draw in drawers.items():
        figure = draw()
        if figure is None:
            continue
        written[title] = _save(figure, out / FIGURES[title])
    return written


def _new_figure(width: float, height: float) -> Figure:
    # constrained layout keeps titles, tick labels and the outside legends from overlapping
    figure = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(figure)
    return figure


def _save(figure: Figure, path: Path) -> Path:
    try:
        with atomic_open(path, "wb") as fh:
            figure.savefig(fh, format="png")  # constrained layout already fits the canvas
    finally:
        figure.clear()  # no pyplot registry to close it from; drop the artists now
    return path


def _wrap(text: str, figure: Figure, per_inch: float = 11.0) -> str:
    """``text`` broken into lines that fit the figure's width (about ``per_inch`` characters
    per inch: 11 for the medium font, 18 for x-small)."""
    return textwrap.fill(text, max(20, int(per_inch * figure.get_figwidth())))


def _episode_name(scenario_name: str, index: int) -> str:
    return f"{scenario_name} (#{index})"


def _clearance_text(value: float) -> str:
    return "no obstacles" if math.isinf(value) else f"min clr {value:+.2f} m"


def _episode_rows(run: RunResult):
    return list(zip(run.scenarios, run.traces, run.episodes, strict=True))


def _first(flags: np.ndarray) -> int | None:
    """Index of the first judged (k >= 1) True, or None."""
    hits = np.flatnonzero(flags[1:])
    return int(hits[0]) + 1 if len(hits) else None


# --------------------------------------------------------------------------- 1. trajectories


def _finite_prefix(states: np.ndarray) -> np.ndarray:
    ok = np.isfinite(states[:, :3]).all(axis=1)
    bad = np.flatnonzero(~ok)
    return states[: bad[0]] if len(bad) else states


def _trajectories(run: RunResult, max_panels: int) -> Figure | None:
    rows = _episode_rows(run)
    chosen = [i for i in trajectory_order(run.episodes) if len(_finite_prefix(rows[i][1].states))][
        : max(0, max_panels)
    ]
    if not chosen:
        return None
    cols = min(6, len(chosen))
    nrows = math.ceil(len(chosen) / cols)
    legend = _trajectory_legend()
    width = max(2.45 * cols, 4.8)  # room for the title and the legend even for one panel
    ncol = min(len(legend), int(width / 1.6))  # a legend entry takes up to ~1.6 in
    figure = _new_figure(width, 2.55 * nrows + 0.45 + 0.25 * math.ceil(len(legend) / ncol))
    axes = np.atleast_1d(figure.subplots(nrows, cols, squeeze=False)).ravel()
    for slot, ax in enumerate(axes):
        if slot >= len(chosen):
            ax.set_visible(False)
            continue
        i = chosen[slot]
        scenario, trace, episode = rows[i]
        _trajectory_panel(ax, scenario, trace, episode, i)
        if slot % cols:
            ax.set_ylabel("")
        if slot + cols < len(chosen):
            ax.set_xlabel("")
    counts = {k: sum(outcome(e) == k for e in run.episodes) for k in _RANK}
    title = (
        f"{run.label}: {counted(len(run.episodes), 'episode')}, "
        f"{counted(counts['collision'], 'collision')}, {counted(counts['timeout'], 'timeout')}, "
        f"{counted(counts['success'], 'success')} (showing {len(chosen)}, failures first)"
    )
    figure.suptitle(_wrap(title, figure), fontsize="medium")
    figure.legend(
        handles=legend, loc="outside lower center", ncol=ncol, fontsize="small", frameon=False
    )
    return figure


def family_failures(results: Sequence[RunResult], max_panels: int) -> list[tuple[int, int]]:
    """(run index, episode index) of the failing episodes of ``results`` to draw: round robin
    over the runs that have failures (so every such run shows some), within a run in
    ``trajectory_order`` (collisions first, deepest first), at most ``max_panels``."""
    queues = [
        [(r, i) for i in trajectory_order(run.episodes) if not run.episodes[i].success]
        for r, run in enumerate(results)
    ]
    queues = [q for q in queues if q]
    chosen: list[tuple[int, int]] = []
    while queues and len(chosen) < max(0, max_panels):
        for q in list(queues):
            if len(chosen) >= max_panels:
                break
            chosen.append(q.pop(0))
            if not q:
                queues.remove(q)
    return chosen


def _family_failures(results: Sequence[RunResult], max_panels: int) -> Figure | None:
    chosen = [
        (r, i)
        for r, i in family_failures(results, max_panels)
        if len(_finite_prefix(results[r].traces[i].states))
    ]
    if not chosen:
        return None
    cols = min(6, len(chosen))
    nrows = math.ceil(len(chosen) / cols)
    legend = _trajectory_legend()
    width = max(2.45 * cols, 4.8)
    ncol = min(len(legend), int(width / 1.6))
    figure = _new_figure(width, 2.75 * nrows + 0.45 + 0.25 * math.ceil(len(legend) / ncol))
    axes = np.atleast_1d(figure.subplots(nrows, cols, squeeze=False)).ravel()
    for slot, ax in enumerate(axes):
        if slot >= len(chosen):
            ax.set_visible(False)
            continue
        r, i = chosen[slot]
        run = results[r]
        _trajectory_panel(
            ax,
            run.scenarios[i],
            run.traces[i],
            run.episodes[i],
            i,
            run=f"{run.family}: {run.label}",
        )
        if slot % cols:
            ax.set_ylabel("")
        if slot + cols < len(chosen):
            ax.set_xlabel("")
    failing = sum(not e.success for run in results for e in run.episodes)
    runs = sum(any(not e.success for e in run.episodes) for run in results)
    title = (
        f"Robustness families: {counted(failing, 'failing episode')} in "
        f"{counted(runs, 'run')} (showing {len(chosen)}, collisions first)"
    )
    figure.suptitle(_wrap(title, figure), fontsize="medium")
    figure.legend(
        handles=legend, loc="outside lower center", ncol=ncol, fontsize="small", frameon=False
    )
    return figure


def _trajectory_panel(
    ax, scenario, trace: EpisodeTrace, episode: EpisodeMetrics, i: int, run: str | None = None
):
    states = _finite_prefix(trace.states)
    kind = outcome(episode)
    draw_episode(
        ax,
        obstacles=scenario.obstacle_array(),
        goal=scenario.goal,
        goal_tolerance=scenario.goal_tolerance,
        trajectory=states[:, :3],
        sonar_range=0.0,  # a trail of sonar circles would bury the path at this size
        every=len(states),  # the vessel at the start and at the end
        title=None,
        collision_ring=True,
    )
    _square_view(ax)  # every panel the same size, whatever the layout's extent
    ax.plot(states[:, 0], states[:, 1], color=OUTCOME_COLORS[kind], lw=1.4, zorder=4.5)
    ax.plot(
        *states[0, :2],
        ls="none",
        marker="o",
        ms=3.5,
        mfc="white",
        mec=COLORS["vessel_edge"],
        mew=0.8,
        zorder=6,
    )
    hit = _first(trace.collided[: len(states)])
    if hit is not None:
        ax.plot(*states[hit, :2], ls="none", marker="x", ms=6, mew=1.6, color="black", zorder=6)
    title = f"{_episode_name(scenario.name, i)}\n{kind}, {_clearance_text(episode.min_clearance)}"
    if run is not None:
        title = f"{textwrap.shorten(run, 34)}\n{title}"
    ax.set_title(title, fontsize="x-small" if run else "small", color=OUTCOME_COLORS[kind])
    ax.tick_params(labelsize="x-small")
    ax.locator_params(nbins=4)  # few ticks: readable at this size, and ticks dominate draw time
    ax.xaxis.label.set_size("small")
    ax.yaxis.label.set_size("small")


def _square_view(ax) -> None:
    """Widen the shorter side of the fitted view, centred, so the equal-aspect panel is square."""
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    half = 0.5 * max(x1 - x0, y1 - y0)
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    ax.set_xlim(cx - half, cx + half)
    ax.set_ylim(cy - half, cy + half)


def _trajectory_legend() -> list[Line2D]:
    def marker(label, color, shape="o", edge="none", size=8, **kw):
        return Line2D(
            [], [], ls="none", marker=shape, ms=size, mfc=color, mec=edge, label=label, **kw
        )

    paths = [Line2D([], [], color=c, lw=2, label=k) for k, c in OUTCOME_COLORS.items()]
    return [
        *paths,
        marker("obstacle", COLORS["obstacle"]),
        Line2D(
            [],
            [],
            color=COLORS["obstacle"],
            alpha=0.6,
            ls="--",
            lw=1,
            label="collision distance (2 r)",
        ),
        marker("destination", COLORS["goal"]),
        marker("start", "white", edge=COLORS["vessel_edge"], size=5),
        marker("first contact", "black", shape="x", edge="black", size=6, mew=1.6),
    ]


# --------------------------------------------------------------------------- 2. rates


def _summary(run: RunResult) -> dict:
    return run.summary if run.summary else aggregate(run.episodes)


def _run_label(run: RunResult) -> str:
    lines = [run.family] if run.label == run.family else [run.family, textwrap.fill(run.label, 13)]
    return "\n".join([*lines, f"n = {len(run.episodes)}"])


def _rates(results: list[RunResult]) -> Figure | None:
    runs = [r for r in results if r.episodes]
    if not runs:
        return None
    figure = _new_figure(max(6.0, 1.1 * len(runs) + 1.8), 4.4)
    ax = figure.add_subplot()
    x = np.arange(len(runs))
    width = 0.38
    for offset, key in ((-0.5, "success"), (0.5, "collision")):
        rates = [_summary(r)[key] for r in runs]
        value = np.array([s["rate"] for s in rates], dtype=float)
        lo = np.array([s["ci95"][0] for s in rates], dtype=float)
        hi = np.array([s["ci95"][1] for s in rates], dtype=float)
        yerr = np.vstack([value - lo, hi - value]).clip(min=0.0)
        ax.bar(
            x + offset * width,
            value,
            width,
            color=OUTCOME_COLORS[key],
            label=f"{key} rate",
            yerr=yerr,
            capsize=3,
            error_kw={"lw": 1.0, "ecolor": "#333333"},
        )
    for boundary in np.flatnonzero(
        [a.family != b.family for a, b in zip(runs[:-1], runs[1:], strict=True)]
    ):
        ax.axvline(boundary + 0.5, color="#bbbbbb", lw=0.8)
    ax.set_xticks(x, [_run_label(r) for r in runs], fontsize="small")
    ax.set_xlim(-0.6, len(runs) - 0.4)
    ax.set_ylim(0.0, 1.0)
    ax.set_ylabel("share of episodes")
    ax.grid(True, axis="y", alpha=0.3)
    ax.set_axisbelow(True)
    ax.set_title("Success and collision rate per run, Wilson 95 % intervals", fontsize="medium")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small", frameon=False)
    return figure


# --------------------------------------------------------------------------- 3. clearance


def _clearance(results: list[RunResult]) -> Figure | None:
    nominal, skipped = finite_clearances(results[0].episodes)
    combined, skipped_all = finite_clearances([e for r in results for e in r.episodes])
    others = len(results) > 1
    if not len(nominal) and not (others and len(combined)):
        return None
    figure = _new_figure(6.4, 3.8)
    ax = figure.add_subplot()
    pool = combined if others else nominal
    edges = np.histogram_bin_edges(pool, bins=min(40, max(8, int(np.sqrt(len(pool))))))
    if edges[0] == edges[-1]:  # one distinct value
        edges = np.linspace(edges[0] - 0.5, edges[0] + 0.5, 9)
    if len(nominal):
        ax.hist(
            nominal,
            bins=edges,
            weights=np.full(len(nominal), 1 / len(nominal)),
            color=COLORS["sonar"],
            edgecolor=COLORS["goal"],
            lw=0.6,
            label=f"{results[0].label} ({len(nominal)} episodes)",
        )
    if others and len(combined):
        ax.hist(
            combined,
            bins=edges,
            weights=np.full(len(combined), 1 / len(combined)),
            histtype="step",
            color="#636363",
            lw=1.2,
            alpha=0.8,
            label=f"all runs ({len(combined)} episodes)",
        )
    x0, x1 = ax.get_xlim()  # keep the boundary in view even when every episode is clear of it
    x0, x1 = min(x0, -0.05 * (x1 - x0)), max(x1, 0.05 * (x1 - x0))
    ax.set_xlim(x0, x1)
    ax.axvspan(
        x0,
        0.0,
        color=COLORS["obstacle"],
        alpha=0.07,
        lw=0,
        zorder=0,
        label="inside a collision disc",
    )
    ax.axvline(0.0, color=COLORS["obstacle"], lw=1.4, ls="--", label="collision boundary")
    ax.set_xlabel("minimum clearance to the nearest collision disc [m]  (< 0: inside)")
    ax.set_ylabel("share of episodes")
    ax.grid(True, alpha=0.3)
    ax.set_axisbelow(True)
    notes = []
    if skipped:
        notes.append(f"{skipped} {results[0].label} episode{'s' * (skipped != 1)}")
    if others and skipped_all > skipped:
        notes.append(f"{skipped_all - skipped} more in other runs")
    note = f"\n{' + '.join(notes)} without obstacles (clearance ∞) skipped" if notes else ""
    ax.set_title(f"Per-episode minimum clearance{note}", fontsize="medium")
    ax.legend(loc="best", fontsize="small")
    return figure


# --------------------------------------------------------------------------- 4. controls


def _action_note() -> str:
    words = [
        f"{k} = thrust {'+' if du > 0 else '−'}, {'port' if dr > 0 else 'starboard'}"
        for k, (du, dr) in enumerate(ACTIONS)
    ]
    return "actions: " + "; ".join(words)


def _controls(run: RunResult, n: int, h: float) -> Figure | None:
    rows = _episode_rows(run)
    chosen = [i for i in worst_episodes(run.episodes, len(rows)) if _controls_ok(rows[i][1])][
        : max(0, n)
    ]
    if not chosen:
        return None
    cols = len(chosen)
    figure = _new_figure(3.3 * cols + 0.6, 6.2)
    grid = figure.subplots(3, cols, squeeze=False, sharex="col")
    for c, i in enumerate(chosen):
        scenario, trace, episode = rows[i]
        ax_u, ax_r, ax_a = grid[:, c]
        taus = np.asarray(trace.taus, dtype=float)
        kind = outcome(episode)
        plot_controls(
            (ax_u, ax_r),
            taus[:, 0],
            taus[:, 1],
            h,
            title=f"{_episode_name(scenario.name, i)}\n{kind}, "
            f"{_clearance_text(episode.min_clearance)}",
        )
        ax_u.title.set_color(OUTCOME_COLORS[kind])
        ax_u.title.set_fontsize("small")
        actions = np.asarray(trace.actions)
        t = np.arange(len(actions) + 1) * h
        ax_a.step(t, np.append(actions, actions[-1]), where="post", color="#444444", lw=1.2)
        ax_a.set_yticks(range(len(ACTIONS)))
        ax_a.set_ylim(-0.4, len(ACTIONS) - 0.6)
        ax_a.set_xlim(t[0], t[-1])
        ax_a.grid(True, alpha=0.3)
        ax_a.set_ylabel("action")
        ax_r.set_xlabel("")
        ax_a.set_xlabel("t [s]")
        hit = _first(trace.collided)
        for ax in (ax_u, ax_r, ax_a):
            if hit is not None:
                ax.axvline(hit * h, color=OUTCOME_COLORS["collision"], ls="--", lw=1.0)
            if c:
                ax.set_ylabel("")
    note = f"{_action_note()}; t = k · h, h = {h:g} s"
    if any(_first(rows[i][1].collided) is not None for i in chosen):
        note += "; dashed line: first contact (the first step inside a collision disc)"
    figure.supxlabel(_wrap(note, figure, per_inch=18), fontsize="x-small")
    title = (
        f"{run.label}: the {cols} episode{'s' * (cols != 1)} with the smallest minimum clearance"
    )
    figure.suptitle(_wrap(title, figure), fontsize="medium")
    return figure


def _controls_ok(trace: EpisodeTrace) -> bool:
    taus = np.asarray(trace.taus, dtype=float)
    return len(trace.actions) > 0 and taus.ndim == 2 and bool(np.isfinite(taus).all())
