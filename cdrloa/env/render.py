"""Figures in the paper's visual language (§5), for env frames and experiment reports.

Red discs are obstacles, the dark-blue disc is the destination, a trail of light-blue circles
shows the sonar range r_d, and pentagons inside them sketch the vessel every few steps with the
acute bow vertex pointing along the heading psi. World frame: x right, y up, psi in rad from +x
counter-clockwise.

Only the object-oriented matplotlib API is used (``Figure`` + ``FigureCanvasAgg``): no pyplot
state, no backend switch, no window, so everything works headless and in worker processes.
Inputs are plain numbers and arrays; this module imports nothing else from cdrloa.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PatchCollection, PolyCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle

from ..util import checks
from ..util.atomic import atomic_open

__all__ = [
    "COLORS",
    "VESSEL_LENGTH",
    "VESSEL_WIDTH",
    "FrameRenderer",
    "draw_episode",
    "plot_controls",
    "plot_episode",
    "render_frame",
    "vessel_outline",
]

# CyberShip II, the model-scale vessel of the paper's dynamics.
VESSEL_LENGTH = 1.2  # m
VESSEL_WIDTH = 0.6  # m

COLORS = {
    "obstacle": "#d62728",
    "goal": "#08306b",
    "sonar": "#9ecae1",
    "sonar_detect": "#fdae6b",  # orange tint: sonar saw an obstacle at this pose
    "vessel_edge": "#111111",
    "vessel_face": "#f7f7f7",
    "path": "#555555",
}

_SAVE_FORMATS = {".png": "png", ".pdf": "pdf", ".svg": "svg"}


# --------------------------------------------------------------------------- geometry


def vessel_outline(x: float, y: float, psi: float, scale: float = 1.0) -> np.ndarray:
    """The vessel pentagon at pose (x, y, psi): a rectangle with a pointed bow.

    Returns a (5, 2) array of vertices, counter-clockwise, the acute bow tip first. The shape is
    VESSEL_LENGTH x VESSEL_WIDTH times ``scale``, centred on (x, y).
    """
    checks.number("x", x)
    checks.number("y", y)
    checks.number("psi", psi)
    checks.positive("scale", scale)
    half_l, half_w = 0.5 * VESSEL_LENGTH * scale, 0.5 * VESSEL_WIDTH * scale
    shoulder = half_l - 0.8 * VESSEL_WIDTH * scale  # bow 0.8 W long -> tip angle ~64 deg, acute
    body = np.array(
        [
            [half_l, 0.0],  # bow tip
            [shoulder, half_w],  # port shoulder
            [-half_l, half_w],  # port stern
            [-half_l, -half_w],  # starboard stern
            [shoulder, -half_w],  # starboard shoulder
        ]
    )
    c, s = np.cos(psi), np.sin(psi)
    return body @ np.array([[c, s], [-s, c]]) + (x, y)


# --------------------------------------------------------------------------- validation


def _array(name: str, value, shape: tuple) -> np.ndarray:
    """value as a finite float array; ``shape`` uses None for a free dimension."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be numeric, got {value!r}") from None
    if arr.ndim != len(shape) or any(
        n is not None and n != m for n, m in zip(shape, arr.shape, strict=True)
    ):
        want = "(" + ", ".join("N" if n is None else str(n) for n in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or Inf")
    return arr


def _episode_inputs(obstacles, goal, goal_tolerance, trajectory, sonar_range, sonar_flags):
    obstacles = _array("obstacles", obstacles, (None, 3))
    if (obstacles[:, 2] <= 0).any():
        raise ValueError("obstacles radii (column 2) must be > 0")
    goal = _array("goal", goal, (2,))
    goal_tolerance = checks.positive("goal_tolerance", goal_tolerance)
    trajectory = _array("trajectory", trajectory, (None, 3))
    if len(trajectory) == 0:
        raise ValueError("trajectory must hold at least one pose (the start)")
    sonar_range = checks.non_negative("sonar_range", sonar_range)
    if sonar_flags is not None:
        sonar_flags = _array("sonar_flags", sonar_flags, (len(trajectory),))
        if not np.isin(sonar_flags, (0.0, 1.0)).all():
            raise ValueError("sonar_flags must hold only 0/1 values")
        sonar_flags = sonar_flags.astype(bool)
    return obstacles, goal, goal_tolerance, trajectory, sonar_range, sonar_flags


def _bounds(bounds, obstacles, goal, goal_tolerance, trajectory, reach):
    """Explicit (xmin, xmax, ymin, ymax), or everything drawn plus a margin."""
    if bounds is not None:
        b = _array("bounds", bounds, (4,))
        if not (b[0] < b[1] and b[2] < b[3]):
            raise ValueError(
                f"bounds must be (xmin, xmax, ymin, ymax) with min < max, got {bounds}"
            )
        return tuple(b)
    # Each item is a disc (x, y, r) whose extent must be visible.
    discs = np.vstack(
        [
            np.column_stack([obstacles[:, :2], 2.0 * obstacles[:, 2]]),
            [[goal[0], goal[1], goal_tolerance]],
            np.column_stack([trajectory[:, :2], np.full(len(trajectory), reach)]),
        ]
    )
    lo = (discs[:, :2] - discs[:, 2:]).min(axis=0)
    hi = (discs[:, :2] + discs[:, 2:]).max(axis=0)
    pad = 0.05 * (hi - lo).max() + 0.5  # m; keeps circles off the axes frame
    return lo[0] - pad, hi[0] + pad, lo[1] - pad, hi[1] + pad


# --------------------------------------------------------------------------- drawing


def _episode_artists(
    *,
    obstacles,
    goal,
    goal_tolerance: float,
    trajectory,
    sonar_range: float,
    sonar_flags=None,
    every: int = 5,
    title: str | None = None,
    bounds=None,
    vessel_scale: float = 1.0,
    collision_ring: bool = True,
):
    """Validate an episode and build its artists (not yet on any Axes), bottom layer first.

    Returns (artists, bounds, title, has_flags). Shared by draw_episode and FrameRenderer so
    the report figures and the env frames cannot drift apart.
    """
    obstacles, goal, goal_tolerance, trajectory, sonar_range, sonar_flags = _episode_inputs(
        obstacles, goal, goal_tolerance, trajectory, sonar_range, sonar_flags
    )
    every = checks.count("every", every)
    vessel_scale = checks.positive("vessel_scale", vessel_scale)
    reach = max(sonar_range, 0.5 * VESSEL_LENGTH * vessel_scale)
    bounds = _bounds(bounds, obstacles, goal, goal_tolerance, trajectory, reach)

    shown = np.arange(0, len(trajectory), every)
    if shown[-1] != len(trajectory) - 1:
        shown = np.append(shown, len(trajectory) - 1)
    poses = trajectory[shown]

    # One collection per layer keeps a frame cheap even for long episodes. zorder: the pale
    # sonar circles beneath the obstacles, the vessel above everything.
    artists = []
    if sonar_range > 0:
        detected = np.zeros(len(shown), bool) if sonar_flags is None else sonar_flags[shown]
        faces = np.where(detected, COLORS["sonar_detect"], COLORS["sonar"])
        circles = [Circle(p[:2], sonar_range) for p in poses]
        artists.append(
            PatchCollection(
                circles, facecolors=faces, edgecolors=faces, alpha=0.3, lw=0.8, zorder=1
            )
        )
    if len(obstacles) and collision_ring:
        artists.append(
            PatchCollection(
                [Circle(o[:2], 2.0 * o[2]) for o in obstacles],
                facecolors="none",
                edgecolors=COLORS["obstacle"],
                alpha=0.45,
                linestyles="--",
                lw=0.8,
                zorder=2,
            )
        )
    if len(obstacles):
        artists.append(
            PatchCollection(
                [Circle(o[:2], o[2]) for o in obstacles],
                facecolors=COLORS["obstacle"],
                edgecolors="none",
                zorder=3,
            )
        )
    artists.append(Circle(goal, goal_tolerance, color=COLORS["goal"], zorder=3))
    artists.append(
        Line2D(trajectory[:, 0], trajectory[:, 1], color=COLORS["path"], lw=0.8, zorder=4)
    )
    artists.append(
        PolyCollection(
            [vessel_outline(*p, scale=vessel_scale) for p in poses],
            facecolors=COLORS["vessel_face"],
            edgecolors=COLORS["vessel_edge"],
            lw=0.8,
            zorder=5,
        )
    )
    title = None if title is None else str(title)
    return artists, bounds, title, sonar_flags is not None


def _frame_axes(ax: Axes, bounds) -> None:
    xmin, xmax, ymin, ymax = bounds
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def draw_episode(
    ax: Axes,
    *,
    obstacles,
    goal,
    goal_tolerance: float,
    trajectory,
    sonar_range: float,
    sonar_flags=None,
    every: int = 5,
    title: str | None = None,
    bounds=None,
    vessel_scale: float = 1.0,
    collision_ring: bool = True,
    legend: bool = False,
) -> Axes:
    """Draw one episode onto ``ax`` in the paper's symbols.

    obstacles: (N, 3) x, y, radius; goal: (x, y) with disc radius goal_tolerance; trajectory:
    (T, 3) poses x, y, psi, first = start; sonar_range: r_d (0 draws no sonar circles);
    sonar_flags: optional (T,) 0/1, detected poses get an orange sonar circle. Vessel and sonar
    circle are drawn every ``every`` steps and at the last pose. ``bounds`` = (xmin, xmax, ymin,
    ymax) fixes the view (the env should, so frames don't jump); by default it fits everything.
    ``vessel_scale`` exaggerates the 1.2 m x 0.6 m pentagon; ``collision_ring`` adds a faint
    dashed circle at twice each obstacle radius.
    """
    artists, bounds, title, has_flags = _episode_artists(
        obstacles=obstacles,
        goal=goal,
        goal_tolerance=goal_tolerance,
        trajectory=trajectory,
        sonar_range=sonar_range,
        sonar_flags=sonar_flags,
        every=every,
        title=title,
        bounds=bounds,
        vessel_scale=vessel_scale,
        collision_ring=collision_ring,
    )
    for artist in artists:
        ax.add_artist(artist)
    _frame_axes(ax, bounds)
    if title is not None:
        ax.set_title(title, fontsize="medium")
    if legend:
        ax.legend(handles=_legend_handles(has_flags), loc="best", fontsize="small")
    return ax


def _legend_handles(with_detect: bool) -> list[Line2D]:
    def marker(label, color, shape="o", edge="none", size=9):
        return Line2D([], [], ls="none", marker=shape, ms=size, mfc=color, mec=edge, label=label)

    handles = [
        marker("obstacle", COLORS["obstacle"]),
        marker("destination", COLORS["goal"]),
        marker("sonar range", COLORS["sonar"], size=12),
        marker("vessel", COLORS["vessel_face"], shape="p", edge=COLORS["vessel_edge"]),
    ]
    if with_detect:
        handles.insert(3, marker("sonar: obstacle seen", COLORS["sonar_detect"], size=12))
    return handles


# --------------------------------------------------------------------------- raster frames


class FrameRenderer:
    """A cached Agg figure turning episodes into (height, width, 3) uint8 RGB frames.

    Hold one per env. Laying out the axes (ticks, labels) costs most of a full redraw, so it is
    drawn once per ``bounds`` and kept as a background; each frame restores it and blits the
    episode on top. Pass fixed ``bounds``: with automatic bounds every frame is a full redraw.
    """

    def __init__(self, width: int = 480, height: int = 480, dpi: int = 100):
        self.width = checks.count("width", width)
        self.height = checks.count("height", height)
        dpi = checks.count("dpi", dpi)
        # +1e-3 px: Agg truncates the canvas size to int, and w / dpi * dpi can land just below w.
        size = ((self.width + 1e-3) / dpi, (self.height + 1e-3) / dpi)
        self.figure = Figure(figsize=size, dpi=dpi)
        self.canvas = FigureCanvasAgg(self.figure)
        self.ax = self.figure.add_axes((0.13, 0.1, 0.84, 0.82))  # fixed: tight_layout is slow
        # A figure-level text, not ax.set_title: placing an axes title needs a tight-bbox pass.
        self._title = self.figure.text(0.55, 0.965, "", ha="center", va="center", animated=True)
        self._bounds = None
        self._background = None

    def render(self, **episode) -> np.ndarray:
        """Draw ``episode`` (the keyword arguments of draw_episode except ``legend``) and
        return the RGB frame."""
        if self.figure is None:
            raise RuntimeError("FrameRenderer is closed")
        artists, bounds, title, _ = _episode_artists(**episode)
        if bounds != self._bounds:
            self.ax.clear()
            _frame_axes(self.ax, bounds)
            self.canvas.draw()  # lays out the empty axes; aspect is applied here
            self._background = self.canvas.copy_from_bbox(self.figure.bbox)
            self._bounds = bounds
        self.canvas.restore_region(self._background)
        for artist in sorted(artists, key=lambda a: a.get_zorder()):  # as Axes.draw does
            artist.set_animated(True)  # never part of the cached background
            self.ax.add_artist(artist)
            self.ax.draw_artist(artist)
            artist.remove()
        for spine in self.ax.spines.values():  # data circles are clipped onto the frame line
            self.ax.draw_artist(spine)
        self._title.set_text(title or "")
        self.figure.draw_artist(self._title)
        rgba = np.asarray(self.canvas.buffer_rgba())
        if rgba.shape[:2] != (self.height, self.width):  # guards the size rounding above
            raise RuntimeError(f"canvas is {rgba.shape[:2]}, expected {(self.height, self.width)}")
        return rgba[..., :3].copy()  # copy: the canvas buffer is reused by the next frame

    def to_pixel(self, x: float, y: float) -> tuple[int, int]:
        """(row, col) of world point (x, y) in the frames rendered with the current bounds."""
        if self._bounds is None:
            raise RuntimeError("to_pixel needs a rendered frame first")
        px, py = self.ax.transData.transform((x, y))
        return int(self.height - py), int(px)  # image rows grow downwards, display y upwards

    def close(self) -> None:
        if self.figure is not None:
            self.figure.clear()
        self.figure = self.canvas = self.ax = self._title = self._background = None

    def __enter__(self) -> FrameRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def render_frame(*, width: int = 480, height: int = 480, **episode) -> np.ndarray:
    """One-off frame; for a stream of frames keep a FrameRenderer instead."""
    with FrameRenderer(width, height) as renderer:
        return renderer.render(**episode)


# --------------------------------------------------------------------------- report figures


def _save_atomic(figure: Figure, path) -> Path:
    """Save to a temp file beside ``path`` and rename, so readers never see half a figure."""
    path = Path(path)
    fmt = _SAVE_FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise ValueError(f"path must end in one of {sorted(_SAVE_FORMATS)}, got {str(path)!r}")
    with atomic_open(path, "wb") as fh:
        figure.savefig(fh, format=fmt, bbox_inches="tight")
    return path


def plot_episode(path, *, figsize=(6.0, 6.0), dpi: int = 150, legend: bool = True, **episode):
    """Save an episode figure (PNG, PDF or SVG by the suffix of ``path``) atomically.

    ``episode`` takes the keyword arguments of draw_episode. Returns the written Path.
    """
    figure = Figure(figsize=figsize, dpi=checks.count("dpi", dpi))
    FigureCanvasAgg(figure)
    draw_episode(figure.add_subplot(), legend=legend, **episode)
    return _save_atomic(figure, path)


def plot_controls(target, tau_u, tau_r, dt: float, *, title: str | None = None):
    """Step plots of the control sequence tau_u [N] and tau_r [N m] over time (paper Fig. 5).

    ``target`` is a file path (a two-panel figure saved atomically, the Path is returned), a
    pair of Axes (one signal each) or one Axes (both signals, with a legend). tau[k] is held
    over [k dt, (k+1) dt), as a zero-order hold applies it.
    """
    tau_u = _array("tau_u", tau_u, (None,))
    tau_r = _array("tau_r", tau_r, (len(tau_u),))
    if len(tau_u) == 0:
        raise ValueError("tau_u must hold at least one control")
    dt = checks.positive("dt", dt)
    t = np.arange(len(tau_u) + 1) * dt
    signals = [
        (r"$\tau_u$ [N]", np.append(tau_u, tau_u[-1]), "#1f77b4"),
        (r"$\tau_r$ [N$\cdot$m]", np.append(tau_r, tau_r[-1]), "#d62728"),
    ]

    if isinstance(target, Axes):
        for label, values, color in signals:
            target.step(t, values, where="post", label=label, color=color, lw=1.2)
        target.set_ylabel("control")
        target.legend(loc="best", fontsize="small")
        axes = [target]
    elif (
        isinstance(target, Sequence)
        and len(target) == 2
        and all(isinstance(a, Axes) for a in target)
    ):
        axes = list(target)
        for a, (label, values, color) in zip(axes, signals, strict=True):
            a.step(t, values, where="post", color=color, lw=1.2)
            a.set_ylabel(label)
    elif isinstance(target, (str, os.PathLike)):
        figure = Figure(figsize=(6.0, 4.0), dpi=150)
        FigureCanvasAgg(figure)
        pair = figure.subplots(2, 1, sharex=True)
        plot_controls(list(pair), tau_u, tau_r, dt, title=title)
        return _save_atomic(figure, target)
    else:
        raise ValueError(f"target must be a path, an Axes or a pair of Axes, got {target!r}")

    for a in axes:
        a.set_xlim(t[0], t[-1])
        a.grid(True, alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    if title is not None:
        axes[0].set_title(str(title), fontsize="medium")
    return axes
