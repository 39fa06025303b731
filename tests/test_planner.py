"""cdrloa.world.planner: exact shortest paths among inflated discs to the goal disc; verdicts."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from cdrloa.world.layouts import random_scenario
from cdrloa.world.planner import (
    DEFAULT_MARGIN,
    DEFAULT_MAX_PATH_LENGTH,
    NO_PATH,
    OK,
    START_BLOCKED,
    TOO_LONG,
    plan_path,
)
from cdrloa.world.scenario import Obstacle, Scenario, ScenarioError, paper_scenario

TOL = 1.6  # goal_tolerance
CD = 1.6  # collision distance of a radius-0.8 obstacle


def segment_distance(p, a, b) -> float:
    p, a, b = (np.asarray(v, dtype=float) for v in (p, a, b))
    d = b - a
    t = np.clip(np.dot(p - a, d) / max(np.dot(d, d), 1e-300), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + t * d)))


def clearance(plan, scenario) -> float:
    """Smallest distance from the waypoint polyline to a collision disc's edge."""
    w = plan.waypoints
    return min(
        segment_distance((o.x, o.y), w[k], w[k + 1]) - o.collision_distance
        for o in scenario.obstacles
        for k in range(len(w) - 1)
    )


def ring(n: int, radius: float, goal=(12.0, 0.0)) -> Scenario:
    """``n`` obstacles evenly on a circle of ``radius`` around the goal."""
    obstacles = tuple(
        Obstacle(
            goal[0] + radius * math.cos(2 * math.pi * k / n),
            goal[1] + radius * math.sin(2 * math.pi * k / n),
        )
        for k in range(n)
    )
    return Scenario("ring", (0.0, 0.0, 0.0), goal, obstacles)


def test_free_space_gives_the_straight_run_to_the_rim():
    s = Scenario("free", (0.0, 0.0, 0.0), (6.0, 8.0), (Obstacle(0.0, 8.0),))  # off the line
    plan = plan_path(s)
    assert plan.solvable and plan.status == OK and plan.reason == ""
    assert plan.length == pytest.approx(10.0 - TOL)
    np.testing.assert_allclose(plan.waypoints, [[0.0, 0.0], [6.0 * 0.84, 8.0 * 0.84]])
    assert plan.margin == DEFAULT_MARGIN


def test_a_blocking_disc_gives_the_exact_detour():
    """Start, obstacle and goal in a line, 5 m apart: the shortest path runs along a tangent,
    round the inflated circle (radius R) and along the tangent toward the goal, ending on the
    goal disc's rim."""
    s = Scenario("block", (0.0, 0.0, 0.0), (10.0, 0.0), (Obstacle(5.0, 0.0),))
    plan = plan_path(s)
    r = CD + DEFAULT_MARGIN
    tangent, alpha = math.sqrt(25.0 - r * r), math.acos(r / 5.0)
    exact = 2 * tangent + r * (math.pi - 2 * alpha) - TOL
    assert plan.solvable
    assert plan.length == pytest.approx(exact, rel=1e-3)  # the arc is sampled by chords
    assert 10.0 - TOL < plan.length < exact + 1e-9
    assert clearance(plan, s) == pytest.approx(DEFAULT_MARGIN, abs=0.005)
    # the length is the waypoints' length, and the path ends on the rim
    assert plan.length == pytest.approx(np.sum(np.hypot(*np.diff(plan.waypoints, axis=0).T)))
    assert math.dist(plan.waypoints[-1], s.goal) == pytest.approx(TOL)
    assert plan.waypoints.shape[1] == 2 and not plan.waypoints.flags.writeable


def test_a_wider_margin_gives_a_longer_path_and_more_clearance():
    s = paper_scenario()
    tight, wide = plan_path(s, margin=0.0), plan_path(s, margin=1.0)
    assert 10.0 < tight.length < wide.length < DEFAULT_MAX_PATH_LENGTH
    assert clearance(tight, s) == pytest.approx(0.0, abs=0.005)
    assert clearance(wide, s) == pytest.approx(1.0, abs=0.005)


def test_plans_keep_the_margin_on_random_scenarios():
    rng = np.random.default_rng(7)
    for _ in range(100):
        s = random_scenario(rng, n_obstacles=(2, 8), min_gap=-0.5, max_tries=100_000)
        plan = plan_path(s, max_path_length=math.inf)
        assert plan.status == OK
        assert clearance(plan, s) > DEFAULT_MARGIN - 0.005  # chords cut arcs by < 3 mm
        assert tuple(plan.waypoints[0]) == s.start[:2]
        assert math.dist(plan.waypoints[-1], s.goal) == pytest.approx(TOL)
        # nothing before the end is already in the goal disc
        assert all(math.dist(p, s.goal) > TOL - 1e-9 for p in plan.waypoints[:-1])
        assert plan.length >= math.dist(s.start[:2], s.goal) - TOL - 1e-9


def test_an_enclosed_goal_has_no_path():
    s = ring(8, 4.0)  # neighbouring collision discs overlap: a closed fence
    for margin in (0.0, DEFAULT_MARGIN):
        plan = plan_path(s, margin=margin, max_path_length=math.inf)
        assert not plan.solvable and plan.status == NO_PATH
        assert plan.waypoints.shape == (0, 2) and plan.length == math.inf
        assert "no path" in plan.reason and f"{margin} m" in plan.reason


def test_a_gap_narrower_than_twice_the_margin_is_not_threaded():
    gap = 0.8  # between neighbouring collision discs of the fence
    s = ring(7, (2 * CD + gap) / (2 * math.sin(math.pi / 7)))
    assert plan_path(s, margin=0.3, max_path_length=math.inf).solvable  # 0.8 > 2 * 0.3
    closed = plan_path(s, margin=0.5, max_path_length=math.inf)  # 0.8 < 2 * 0.5
    assert closed.status == NO_PATH


def test_a_path_longer_than_the_horizon_is_too_long_but_kept():
    s = paper_scenario()
    full = plan_path(s, max_path_length=math.inf)
    short = plan_path(s, max_path_length=full.length - 0.01)
    assert not short.solvable and short.status == TOO_LONG
    assert "max_path_length" in short.reason and f"{full.length:.2f}" in short.reason
    assert short.length == full.length
    np.testing.assert_array_equal(short.waypoints, full.waypoints)
    assert plan_path(s, max_path_length=full.length + 0.01).solvable


def test_a_start_inside_the_margin_is_refused():
    # a valid scenario (0.2 m outside the collision disc), but inside the 0.5 m margin
    s = Scenario("tight", (0.0, 0.0, 0.0), (10.0, 0.0), (Obstacle(0.0, CD + 0.2),))
    plan = plan_path(s)
    assert plan.status == START_BLOCKED and "obstacles[0]" in plan.reason
    assert plan_path(s, margin=0.1).solvable


def test_obstacles_overlapping_the_goal_disc():
    """The goal 0.1 m outside collision discs that cover part of its disc: the path still ends
    on the rim, outside every inflated disc."""
    s = Scenario(
        "hug",
        (0.0, 0.0, 0.0),
        (10.0, 0.0),
        (Obstacle(8.25, 0.0), Obstacle(8.8, 1.6), Obstacle(8.8, -1.6)),
    )
    for margin in (0.0, 0.3):
        plan = plan_path(s, margin=margin, max_path_length=math.inf)
        assert plan.solvable
        assert clearance(plan, s) > margin - 0.005
        assert math.dist(plan.waypoints[-1], s.goal) == pytest.approx(TOL)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"margin": -0.1}, "margin = -0.1 must be >= 0"),
        ({"margin": math.nan}, "margin"),
        ({"margin": math.inf}, "margin"),
        ({"margin": "0.3"}, "margin = '0.3' must be a number"),
        ({"max_path_length": 0.0}, "max_path_length = 0.0 must be positive"),
        ({"max_path_length": True}, "max_path_length = True must be a number"),
    ],
)
def test_bad_arguments_are_named(kwargs, message):
    with pytest.raises(ScenarioError, match=message):
        plan_path(paper_scenario(), **kwargs)


def test_only_scenarios_are_planned():
    with pytest.raises(ScenarioError, match="must be a Scenario"):
        plan_path({"start": (0, 0)})


def test_certification_is_fast():
    """The trainer certifies one scenario per episode: the target is <= 2 ms on average (about
    0.3 ms measured); the bound here leaves room for a loaded machine. CPU time of this
    process, not wall time: other processes on the cores do not count (issue 27 item 18)."""
    rng = np.random.default_rng(3)
    scenarios = [random_scenario(rng) for _ in range(300)]
    t0 = time.process_time()
    plans = [plan_path(s) for s in scenarios]
    mean = (time.process_time() - t0) / len(scenarios)
    assert all(p.solvable for p in plans)
    assert mean < 4e-3
