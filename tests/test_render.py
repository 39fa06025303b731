"""cdrloa.env.render: frames show the paper's symbols where the geometry says, the vessel points
along psi, the cached renderer leaves no trace between frames, and bad input is named."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PolyCollection
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure

from cdrloa.env.render import (
    COLORS,
    VESSEL_LENGTH,
    VESSEL_WIDTH,
    FrameRenderer,
    draw_episode,
    plot_controls,
    plot_episode,
    render_frame,
    vessel_outline,
)

BOUNDS = (-2.0, 16.0, -2.0, 16.0)
OBSTACLES = np.array([[5.0, 9.0, 0.8], [10.0, 3.0, 0.8]])
GOAL = (14.0, 14.0)


def episode(trajectory=None, **overrides) -> dict:
    if trajectory is None:  # a path that stays clear of the obstacles' and goal's centres
        t = np.linspace(0.0, 1.0, 12)
        trajectory = np.column_stack([1.0 + 8.0 * t, 1.0 + 2.0 * t, np.full_like(t, 0.2)])
    args = dict(
        obstacles=OBSTACLES,
        goal=GOAL,
        goal_tolerance=1.6,
        trajectory=trajectory,
        sonar_range=3.0,
        bounds=BOUNDS,
        title="step 12  reward -14.3",
    )
    return args | overrides


def rgb(color: str) -> np.ndarray:
    return np.round(np.array(to_rgb(color)) * 255)


@pytest.fixture
def renderer():
    with FrameRenderer(480, 480) as r:
        yield r


# --------------------------------------------------------------------------- frames


def test_frame_has_requested_shape_and_dtype():
    frame = render_frame(width=320, height=240, **episode())
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
    assert frame.min() < 100 < 200 < frame.max()  # something dark drawn on a light background


def figure_frame(args: dict):
    """Rasterise draw_episode on a plain Figure: the report path, next to FrameRenderer."""
    fig = Figure(figsize=(4.8, 4.8), dpi=100)
    canvas = FigureCanvasAgg(fig)
    ax = draw_episode(fig.add_subplot(), **args)
    canvas.draw()
    frame = np.asarray(canvas.buffer_rgba())[..., :3]

    def to_pixel(x, y):
        px, py = ax.transData.transform((x, y))
        return int(frame.shape[0] - py), int(px)

    return frame, to_pixel


def renderer_frame(args: dict):
    r = FrameRenderer(480, 480)  # left open: to_pixel reads its axes
    return r.render(**args), r.to_pixel


@pytest.mark.parametrize("rasterise", [renderer_frame, figure_frame])
def test_obstacles_are_red_and_goal_is_dark_blue_at_their_pixels(rasterise):
    # Every pose's 3 m sonar circle overlaps an obstacle or the goal: they must stay on top.
    traj = np.array([[5.0, 7.0, 0.0], [9.0, 4.0, 0.0], [12.5, 12.0, 0.0]])
    frame, to_pixel = rasterise(episode(traj, every=1))
    for x, y, _ in OBSTACLES:
        np.testing.assert_allclose(frame[to_pixel(x, y)], rgb(COLORS["obstacle"]), atol=1)
    np.testing.assert_allclose(frame[to_pixel(*GOAL)], rgb(COLORS["goal"]), atol=1)
    # ...and not everywhere: a free-water corner is the white background.
    np.testing.assert_array_equal(frame[to_pixel(15.0, -1.0)], [255, 255, 255])


def test_sonar_circle_is_light_blue_or_tinted_where_an_obstacle_was_seen(renderer):
    pose = np.array([[3.0, 3.0, 0.0]])
    clear = renderer.render(**episode(pose, sonar_flags=[0]))
    row_col = renderer.to_pixel(3.0, 3.0 + 2.0)  # inside the 3 m sonar circle, off the vessel
    seen = renderer.render(**episode(pose, sonar_flags=[1]))
    r, g, b = clear[row_col].astype(int)
    assert b > r and b < 255  # pale blue
    r, g, b = seen[row_col].astype(int)
    assert r > b  # orange tint
    without = renderer.render(**episode(pose, sonar_range=0.0))
    np.testing.assert_array_equal(without[row_col], [255, 255, 255])


def test_frame_changes_when_the_trajectory_changes(renderer):
    base = episode()
    short = renderer.render(**base)
    longer_traj = np.vstack([base["trajectory"], [[9.0, 6.0, 1.2]]])
    longer = renderer.render(**episode(longer_traj))
    assert (short != longer).any(axis=-1).sum() > 200  # a new sonar circle and pentagon


def test_identical_inputs_give_identical_frames_whatever_came_before(renderer):
    first = renderer.render(**episode())
    n_children = len(renderer.ax.get_children())
    renderer.render(**episode(every=1))  # same bounds: the cached background is reused
    assert len(renderer.ax.get_children()) == n_children  # frames leave nothing behind
    other = episode(bounds=(-5.0, 20.0, -5.0, 20.0), title="other", every=2)
    np.testing.assert_array_equal(renderer.render(**other), render_frame(**other))
    again = renderer.render(**episode())
    np.testing.assert_array_equal(again, first)
    np.testing.assert_array_equal(render_frame(**episode()), first)  # a fresh figure agrees


def test_rendered_vessel_points_along_psi(renderer):
    # At world (0.4 L, 0.4 W) x scale from the centre lies the tapered bow's outside when the
    # vessel points +x, but the stern's inside when it points -x.
    scale = 4.0
    probe = (0.4 * VESSEL_LENGTH * scale, 0.4 * VESSEL_WIDTH * scale)
    frames = {}
    for psi in (0.0, np.pi):
        args = episode(np.array([[0.0, 0.0, psi]]), sonar_range=0.0, vessel_scale=scale)
        frames[psi] = renderer.render(**args)[renderer.to_pixel(*probe)]
    np.testing.assert_array_equal(frames[0.0], [255, 255, 255])
    np.testing.assert_allclose(frames[np.pi], rgb(COLORS["vessel_face"]), atol=1)


def test_renderer_after_close_refuses():
    r = FrameRenderer()
    r.close()
    with pytest.raises(RuntimeError, match="closed"):
        r.render(**episode())


# --------------------------------------------------------------------------- geometry and axes


@pytest.mark.parametrize(
    ("psi", "direction"), [(0.0, (1, 0)), (np.pi, (-1, 0)), (np.pi / 2, (0, 1))]
)
def test_vessel_outline_tip_is_first_acute_and_along_psi(psi, direction):
    poly = vessel_outline(2.0, -1.0, psi, scale=2.0)
    assert poly.shape == (5, 2)
    tip = poly[0] - (2.0, -1.0)
    np.testing.assert_allclose(tip, np.array(direction) * VESSEL_LENGTH, atol=1e-12)
    # Interior angles: only the bow is acute (stern corners 90 deg, shoulders obtuse).
    prev, nxt = np.roll(poly, 1, axis=0) - poly, np.roll(poly, -1, axis=0) - poly
    cos = (prev * nxt).sum(1) / np.linalg.norm(prev, axis=1) / np.linalg.norm(nxt, axis=1)
    assert cos[0] > 0.1 and (cos[1:] < 1e-9).all()
    # Real CyberShip II size times scale, whatever the heading.
    body = (poly - (2.0, -1.0)) @ np.array(
        [[np.cos(psi), -np.sin(psi)], [np.sin(psi), np.cos(psi)]]
    )
    np.testing.assert_allclose(np.ptp(body, axis=0), [2 * VESSEL_LENGTH, 2 * VESSEL_WIDTH])


def axes() -> object:
    fig = Figure()
    FigureCanvasAgg(fig)
    return fig.add_subplot()


@pytest.mark.parametrize(("steps", "every", "vessels"), [(12, 5, 4), (11, 5, 3), (1, 5, 1)])
def test_vessel_drawn_every_few_steps_and_at_the_last_pose(steps, every, vessels):
    traj = np.column_stack([np.arange(steps), np.zeros(steps), np.linspace(0, 1, steps)])
    ax = draw_episode(axes(), **episode(traj, every=every))
    (boats,) = [c for c in ax.collections if isinstance(c, PolyCollection)]
    assert len(boats.get_paths()) == vessels
    last = boats.get_paths()[-1].vertices[0]  # bow tip of the last pose's pentagon
    np.testing.assert_allclose(last, vessel_outline(*traj[-1])[0])


def test_automatic_bounds_show_everything_with_equal_aspect():
    traj = np.array([[-3.0, 0.0, 0.0], [1.0, 20.0, 1.0]])
    ax = draw_episode(axes(), **episode(traj, bounds=None))
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    assert x0 < -3.0 - 3.0 and y1 > 20.0 + 3.0  # the sonar circles round the trajectory
    assert x1 > 14.0 + 1.6 and y0 < 0.0 - 3.0  # the goal disc, the start's sonar circle
    assert ax.get_aspect() == 1.0
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("x [m]", "y [m]")


# --------------------------------------------------------------------------- report figures


def test_plot_episode_writes_png_and_pdf_atomically(tmp_path):
    png = plot_episode(tmp_path / "ep.png", **episode())
    pdf = plot_episode(tmp_path / "sub" / "ep.pdf", **episode(sonar_flags=np.ones(12)))
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
    assert pdf.read_bytes()[:5] == b"%PDF-"
    assert png.stat().st_mode & 0o777 == 0o644
    assert sorted(p.name for p in tmp_path.rglob("*") if p.is_file()) == ["ep.pdf", "ep.png"]
    with pytest.raises(ValueError, match="path"):
        plot_episode(tmp_path / "ep.jpeg", **episode())
    assert not (tmp_path / "ep.jpeg").exists()


def test_plot_controls_holds_each_control_over_its_interval(tmp_path):
    tau_u, tau_r = np.array([5.0, 10.0, 5.0]), np.array([5.0, -5.0, -5.0])
    ax = axes()
    plot_controls(ax, tau_u, tau_r, dt=0.5)
    u_line, r_line = ax.get_lines()
    assert u_line.get_drawstyle() == "steps-post"
    np.testing.assert_allclose(u_line.get_xdata(), [0.0, 0.5, 1.0, 1.5])
    np.testing.assert_allclose(u_line.get_ydata(), [5.0, 10.0, 5.0, 5.0])
    np.testing.assert_allclose(r_line.get_ydata(), [5.0, -5.0, -5.0, -5.0])
    out = plot_controls(tmp_path / "controls.png", tau_u, tau_r, dt=0.5)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("overrides", "name"),
    [
        ({"obstacles": np.zeros((2, 2))}, "obstacles"),
        ({"obstacles": [1.0, 2.0, 0.8]}, "obstacles"),
        ({"obstacles": [[1.0, 2.0, -0.8]]}, "obstacles"),
        ({"trajectory": [[0.0, np.nan, 0.0]]}, "trajectory"),
        ({"trajectory": np.zeros((0, 3))}, "trajectory"),
        ({"sonar_range": -1.0}, "sonar_range"),
        ({"sonar_flags": [0, 1]}, "sonar_flags"),
        ({"sonar_flags": np.full(12, 2)}, "sonar_flags"),
        ({"goal": (1.0, 2.0, 3.0)}, "goal"),
        ({"goal_tolerance": 0.0}, "goal_tolerance"),
        ({"every": 0}, "every"),
        ({"bounds": (5.0, 1.0, 0.0, 1.0)}, "bounds"),
        ({"vessel_scale": np.inf}, "vessel_scale"),
    ],
)
def test_bad_episode_input_names_the_argument(renderer, overrides, name):
    with pytest.raises(ValueError, match=name):
        renderer.render(**episode(**overrides))
    with pytest.raises(ValueError, match=name):
        draw_episode(axes(), **episode(**overrides))


@pytest.mark.parametrize(
    ("size", "name"), [((480.0, 480), "width"), ((480, "480"), "height"), ((0, 480), "width")]
)
def test_bad_frame_size_names_the_argument(size, name):
    with pytest.raises(ValueError, match=name):
        render_frame(width=size[0], height=size[1], **episode())


@pytest.mark.parametrize(
    ("args", "name"),
    [(([1.0, 2.0], [1.0], 0.5), "tau_r"), (([1.0], [1.0], 0.0), "dt"), (([], [], 0.5), "tau_u")],
)
def test_bad_controls_name_the_argument(args, name):
    with pytest.raises(ValueError, match=name):
        plot_controls(axes(), *args)
