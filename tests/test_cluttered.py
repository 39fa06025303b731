"""The cluttered layouts: collision discs that overlap (clusters, walls, gaps), certified by the
planner, held out from training, deterministic."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cdrloa.world import planner
from cdrloa.world.layouts import (
    Mixture,
    certified_cluttered_scenario,
    certified_random_scenario,
    cluttered_scenario,
    discs_overlap,
    line_blocked,
    resolve_scenario,
)
from cdrloa.world.scenario import CLEARANCE_MARGIN, OBSTACLE_RADIUS, ScenarioError, paper_scenario
from cdrloa.world.sets import HELD_OUT_TAG, DrawnSet, parse_scenarios

N = 300


@pytest.fixture(scope="module")
def layouts():
    return [certified_cluttered_scenario(np.random.default_rng([i, 77])) for i in range(N)]


def test_cluttered_layouts_follow_their_rules(layouts):
    for s in layouts:
        centres = s.obstacle_array()[:, :2]
        assert 2 <= len(centres) <= 6 and s.start == (0.0, 0.0, 0.0)
        assert 8.0 <= math.hypot(*s.goal) <= 13.0
        gaps = [math.dist(a, b) for i, a in enumerate(centres) for b in centres[i + 1 :]]
        assert min(gaps) >= 2 * OBSTACLE_RADIUS - 1e-12  # one diameter apart at least
        for ob in s.obstacles:  # the scenario's own start/goal clearance holds, and more
            assert math.dist((ob.x, ob.y), (0.0, 0.0)) >= ob.collision_distance + 2.5 - 1e-9
            assert math.dist((ob.x, ob.y), s.goal) >= ob.collision_distance + CLEARANCE_MARGIN


def test_cluttered_layouts_are_certified_with_the_certified_margin(layouts):
    for s in layouts:
        plan = planner.plan_path(s)  # DEFAULT_MARGIN, DEFAULT_MAX_PATH_LENGTH
        assert plan.solvable, (s.name, plan.reason)


def test_cluttered_layouts_pose_what_certified_ones_never_do(layouts):
    """Most cluttered layouts have overlapping discs (a wall or a cluster with no way between)
    and the straight line blocked; certified layouts never overlap."""
    overlap = np.mean([discs_overlap(s) for s in layouts])
    blocked = np.mean([line_blocked(s) for s in layouts])
    assert overlap > 0.7 and blocked > 0.6, (overlap, blocked)
    assert not any(discs_overlap(s) for s in layouts if len(s.obstacles) == 1)
    certified = [certified_random_scenario(np.random.default_rng([i, 77])) for i in range(100)]
    assert not any(discs_overlap(s) for s in certified)
    assert all(line_blocked(s) for s in certified)  # its blocking obstacle cuts the line
    assert discs_overlap(paper_scenario()) and line_blocked(paper_scenario())


def test_a_cluttered_layout_is_a_function_of_the_generator_state():
    a = cluttered_scenario(np.random.default_rng(5))
    b = cluttered_scenario(np.random.default_rng(5))
    c = cluttered_scenario(np.random.default_rng(6))
    assert a == b and a != c


def test_the_held_out_cluttered_set_is_drawn_from_its_own_streams():
    scenarios = parse_scenarios("cluttered:5:11")
    assert [s.name for s in scenarios] == [f"cluttered-11-{i}" for i in range(5)]
    for i, s in enumerate(scenarios):
        rng = np.random.default_rng([11, HELD_OUT_TAG, i])
        assert s == certified_cluttered_scenario(rng, name=s.name)
    lazy = parse_scenarios("cluttered:5:11", lazy=True)
    assert isinstance(lazy, DrawnSet) and list(lazy) == scenarios
    assert parse_scenarios("cluttered:3:11") == scenarios[:3]  # a prefix of the longer set
    # training draws from the env's np_random, seeded with the episode seed: other layouts
    trained = [certified_cluttered_scenario(np.random.default_rng(seed)) for seed in range(200)]
    held_out = {(s.goal, s.obstacles) for s in parse_scenarios("cluttered:200:11")}
    assert not held_out & {(s.goal, s.obstacles) for s in trained}


def test_a_mixture_draws_each_kind_from_the_episode_stream():
    mixture = resolve_scenario(["certified", "cluttered"])
    assert isinstance(mixture, Mixture)
    names = {mixture(np.random.default_rng(seed)).name for seed in range(40)}
    assert names == {"certified", "cluttered"}
    assert mixture(np.random.default_rng(3)) == mixture(np.random.default_rng(3))
    with pytest.raises(ScenarioError, match="a mixture lists layout generators"):
        resolve_scenario(["certified", "bogus"])
    with pytest.raises(ScenarioError, match="a mixture lists layout generators"):
        resolve_scenario([])


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(n_obstacles=(0, 3)), "n_obstacles"),
        (dict(n_obstacles=(4, 2)), "n_obstacles"),
        (dict(goal_distance=(1.0, 5.0)), "goal_distance"),
        (dict(radius=0.0), "radius = 0.0 must be positive"),
        (dict(gap=(2.0, 1.0)), "gap"),
        (dict(start_clearance=True), "start_clearance = True must be a number"),
        (dict(max_tries=0), "max_tries = 0 must be an integer >= 1"),
    ],
)
def test_bad_cluttered_arguments_are_refused_naming_them(kwargs, message):
    with pytest.raises(ScenarioError, match=message):
        cluttered_scenario(np.random.default_rng(0), **kwargs)
