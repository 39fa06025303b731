"""cdrloa.world.scenario: paper layout geometry, random generator guarantees, files, errors."""

from __future__ import annotations

import itertools
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from cdrloa.world.layouts import (
    certification_stats,
    certified_random_scenario,
    random_scenario,
    resolve_scenario,
)
from cdrloa.world.planner import plan_path
from cdrloa.world.scenario import (
    CLEARANCE_MARGIN,
    Obstacle,
    Scenario,
    ScenarioError,
    load_scenario,
    paper_scenario,
    save_scenario,
)
from cdrloa.world.sets import certified_set, parse_scenarios, random_set

# The detour documented in paper_scenario's docstring.
PAPER_CORRIDOR = [(0.0, 0.0), (5.0, -1.5), (11.5, 3.0), (10.0, 8.0)]


def segment_distance(p, a, b) -> float:
    """Distance from point p to the segment a-b."""
    p, a, b = (np.asarray(v, dtype=float) for v in (p, a, b))
    d = b - a
    t = np.clip(np.dot(p - a, d) / np.dot(d, d), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + t * d)))


def polyline_clearance(path, obstacles) -> float:
    """Smallest distance from the polyline to the edge of any collision disc."""
    return min(
        segment_distance((o.x, o.y), a, b) - o.collision_distance
        for o in obstacles
        for a, b in itertools.pairwise(path)
    )


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


# --- paper scenario ---------------------------------------------------------------------------


def test_paper_layout_constants():
    s = paper_scenario()
    assert s.start == (0.0, 0.0, 0.0)
    assert s.goal == (10.0, 8.0)
    assert 3 <= len(s.obstacles) <= 4
    assert all(o.radius == 0.8 and o.collision_distance == 1.6 for o in s.obstacles)
    assert s.goal_tolerance == 1.6
    # reachable in 50 steps of 0.5 s at ~1 m/s with room for a detour
    assert math.dist(s.start[:2], s.goal) < 13.5


def test_paper_layout_blocks_the_straight_line():
    s = paper_scenario()
    blocking = [o for o in s.obstacles if segment_distance((o.x, o.y), s.start[:2], s.goal) < 1.6]
    assert len(blocking) >= 2
    # all discs overlap pairwise: one solid blob, no slit to slip through on the left either
    for a, b in itertools.combinations(s.obstacles, 2):
        assert math.dist((a.x, a.y), (b.x, b.y)) < a.collision_distance + b.collision_distance


def test_paper_layout_leaves_a_wide_corridor():
    s = paper_scenario()
    assert polyline_clearance(PAPER_CORRIDOR, s.obstacles) > 2.0
    length = sum(math.dist(a, b) for a, b in itertools.pairwise(PAPER_CORRIDOR))
    assert length < 20.0  # ~25 s at 1 m/s leaves slack for turning
    assert PAPER_CORRIDOR[0] == s.start[:2] and PAPER_CORRIDOR[-1] == s.goal


def test_paper_start_and_goal_are_clear():
    s = paper_scenario()
    for point in (s.start[:2], s.goal):
        for o in s.obstacles:
            assert math.dist(point, (o.x, o.y)) > o.collision_distance + 2.0


# --- Scenario / Obstacle ----------------------------------------------------------------------


def test_obstacle_array_is_cached_and_read_only():
    s = paper_scenario()
    array = s.obstacle_array()
    assert array.shape == (3, 3) and array.dtype == np.float64
    np.testing.assert_array_equal(array[0], [4.0, 3.2, 0.8])
    assert s.obstacle_array() is array
    with pytest.raises(ValueError):
        array[0, 0] = 1.0


def test_empty_obstacle_array_has_three_columns():
    s = Scenario("open", (0, 0, 0), (5, 5))
    assert s.obstacle_array().shape == (0, 3)


def test_construction_normalises_to_floats_and_tuples():
    s = Scenario("t", [0, 0, 0], [9, 1], [(4, 6), (5, -5, 1)])
    assert s.start == (0.0, 0.0, 0.0) and isinstance(s.start[0], float)
    assert s.goal == (9.0, 1.0)
    assert s.obstacles == (Obstacle(4.0, 6.0, 0.8), Obstacle(5.0, -5.0, 1.0))
    assert s.obstacles[1].collision_distance == 2.0
    hash(s)  # frozen and made of tuples


def test_to_dict_is_json_serialisable_and_round_trips():
    s = paper_scenario()
    data = json.loads(json.dumps(s.to_dict()))
    assert data["start"] == {"x": 0.0, "y": 0.0, "psi": 0.0}
    assert data["obstacles"][1] == {"x": 6.4, "y": 5.12, "radius": 0.8}
    assert Scenario.from_dict(data) == s


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"start": (0.0, 0.0)}, "start = (0.0, 0.0) must be (x, y, psi)"),
        ({"goal": (1.0, 2.0, 3.0)}, "goal = (1.0, 2.0, 3.0) must be (x, y)"),
        ({"goal": (math.nan, 8.0)}, "goal.x = nan must be finite"),
        ({"start": (0.0, math.inf, 0.0)}, "start.y = inf must be finite"),
        ({"start": (0.0, 0.0, True)}, "start.psi = True must be a number (got bool)"),
        ({"goal": ("10", 8.0)}, "goal.x = '10' must be a number (got str)"),
        ({"goal_tolerance": 0.0}, "goal_tolerance = 0.0 must be positive"),
        ({"goal_tolerance": -1.6}, "goal_tolerance = -1.6 must be positive"),
        ({"name": ""}, "name = '' must be a non-empty string"),
        ({"obstacles": (Obstacle(4, 3, -1.0),)}, "obstacles[0].radius = -1.0 must be positive"),
        ({"obstacles": (Obstacle(4, 3), Obstacle(7, 0, 0))}, "obstacles[1].radius = 0"),
        ({"obstacles": ((1, 2, 3, 4),)}, "obstacles[0] = (1, 2, 3, 4) must be an Obstacle"),
    ],
)
def test_invalid_fields_are_named(kwargs, message):
    fields = {"name": "t", "start": (0.0, 0.0, 0.0), "goal": (10.0, 8.0)} | kwargs
    with pytest.raises(ScenarioError) as info:
        Scenario(**fields)
    assert message in str(info.value)


def test_goal_inside_obstacle_is_rejected():
    with pytest.raises(ScenarioError) as info:
        Scenario("t", (0, 0, 0), (4.0, 3.0), (Obstacle(4.0, 3.2),))
    assert (
        "goal (4.0, 3.0) lies inside obstacles[0] (centre (4.0, 3.2), collision distance 1.6)"
        in str(info.value)
    )


def test_start_inside_obstacle_is_rejected():
    with pytest.raises(ScenarioError, match=r"start \(0\.0, 0\.0\) lies inside obstacles\[1\]"):
        Scenario("t", (0, 0, 0), (10, 8), (Obstacle(5, 5), Obstacle(1.0, 0.5)))


def test_start_just_outside_a_disc_needs_the_margin():
    edge = 1.6 + CLEARANCE_MARGIN / 2  # outside the disc, inside the margin
    with pytest.raises(ScenarioError, match=r"start \(0\.0, 0\.0\) is too close to obstacles\[0\]"):
        Scenario("t", (0, 0, 0), (10, 8), (Obstacle(edge, 0.0),))
    Scenario("t", (0, 0, 0), (10, 8), (Obstacle(1.6 + 2 * CLEARANCE_MARGIN, 0.0),))


def test_goal_within_tolerance_of_start_is_rejected():
    with pytest.raises(ScenarioError, match=r"goal \(1\.0, 1\.0\) is within goal_tolerance = 1\.6"):
        Scenario("t", (0, 0, 0), (1.0, 1.0))


# --- random scenarios -------------------------------------------------------------------------


def test_random_same_seed_same_scenario():
    a = random_scenario(np.random.default_rng(123))
    b = random_scenario(np.random.default_rng(123))
    assert a == b
    others = {random_scenario(np.random.default_rng(seed)) for seed in range(20)}
    assert len(others) == 20


def test_random_same_generator_state_same_scenario():
    rng = np.random.default_rng(7)
    rng.random(3)
    clone = np.random.default_rng()
    clone.bit_generator.state = rng.bit_generator.state
    assert random_scenario(rng) == random_scenario(clone)
    assert rng.bit_generator.state == clone.bit_generator.state


def test_random_guarantees_over_many_seeds():
    counts = set()
    for seed in range(200):
        s = random_scenario(np.random.default_rng(seed))
        start, goal = np.array(s.start[:2]), np.array(s.goal)
        distance = float(np.linalg.norm(goal - start))
        assert s.start == (0.0, 0.0, 0.0)
        assert goal[0] >= 0 and goal[1] >= 0, f"seed {seed}: goal outside the first quadrant"
        assert 8.0 <= distance <= 13.0
        assert 2 <= len(s.obstacles) <= 5
        counts.add(len(s.obstacles))
        axis = (goal - start) / distance
        for o in s.obstacles:
            c = np.array([o.x, o.y])
            assert o.radius == 0.8
            assert np.linalg.norm(c - start) >= o.collision_distance + 2.5, f"seed {seed}"
            assert np.linalg.norm(c - goal) >= o.collision_distance + 2.0, f"seed {seed}"
            along = float(np.dot(c - start, axis)) / distance
            lateral = float(axis[0] * (c - start)[1] - axis[1] * (c - start)[0])
            assert 0.2 <= along <= 0.85 and abs(lateral) <= 4.0, f"seed {seed}: outside band"
        for a, b in itertools.combinations(s.obstacles, 2):
            gap = math.dist((a.x, a.y), (b.x, b.y)) - a.collision_distance - b.collision_distance
            assert gap >= 0.5, f"seed {seed}: collision discs {gap:.2f} m apart"
        # the straight run is blocked by at least one collision disc
        assert any(
            segment_distance((o.x, o.y), start, goal) < o.collision_distance for o in s.obstacles
        ), f"seed {seed}: straight line is free"
    assert counts == {2, 3, 4, 5}  # both ends of n_obstacles are drawn


def test_random_heading_flag():
    headings = [
        random_scenario(np.random.default_rng(seed), random_heading=True).start[2]
        for seed in range(30)
    ]
    assert all(-math.pi <= psi < math.pi for psi in headings)
    assert len(set(headings)) == 30


def test_random_respects_custom_parameters():
    for seed in range(30):
        s = random_scenario(
            np.random.default_rng(seed),
            n_obstacles=(3, 3),
            goal_distance=(12.0, 12.0),
            min_gap=1.5,
            start_clearance=1.0,
            radius=0.5,
        )
        assert len(s.obstacles) == 3
        assert math.dist(s.start[:2], s.goal) == pytest.approx(12.0)
        for a, b in itertools.combinations(s.obstacles, 2):
            assert math.dist((a.x, a.y), (b.x, b.y)) >= 1.0 + 1.0 + 1.5
        assert all(math.dist(s.start[:2], (o.x, o.y)) >= 2.0 for o in s.obstacles)


def test_random_without_obstacles():
    s = random_scenario(np.random.default_rng(0), n_obstacles=(0, 0))
    assert s.obstacles == ()


def test_random_impossible_layout_raises():
    with pytest.raises(ScenarioError) as info:
        random_scenario(np.random.default_rng(0), n_obstacles=(20, 20), max_tries=300)
    message = str(info.value)
    assert "no layout found within max_tries = 300" in message
    assert "n_obstacles = (20, 20)" in message


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"n_obstacles": (3, 2)}, "n_obstacles = (3, 2)"),
        ({"n_obstacles": (1.5, 2)}, "n_obstacles = (1.5, 2)"),
        ({"goal_distance": (1.0, 5.0)}, "goal_distance = (1.0, 5.0)"),
        ({"goal_distance": (9.0, 8.0)}, "goal_distance = (9.0, 8.0)"),
        ({"start_clearance": 0.0}, "start_clearance = 0.0"),
        ({"max_tries": 0}, "max_tries = 0"),
        ({"along": (0.5, 1.5)}, "along = (0.5, 1.5)"),
    ],
)
def test_random_rejects_bad_arguments(kwargs, message):
    with pytest.raises(ScenarioError) as info:
        random_scenario(np.random.default_rng(0), **kwargs)
    assert message in str(info.value)


# --- files ------------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".toml", ".json"])
def test_save_load_round_trip(tmp_path, suffix):
    for s in (paper_scenario(), random_scenario(np.random.default_rng(4), random_heading=True)):
        path = save_scenario(s, tmp_path / f"s{suffix}")
        assert load_scenario(path) == s
    assert [p.name for p in tmp_path.iterdir()] == [f"s{suffix}"]  # no temp file left behind


@pytest.mark.parametrize("suffix", [".toml", ".json"])
def test_round_trip_of_awkward_name(tmp_path, suffix):
    s = Scenario('ha"rb\\our\n\t\x7f é ⚓', (0.1, -0.2, 3.0), (7.0, 9.5), (Obstacle(3, 4, 1e-3),))
    assert load_scenario(save_scenario(s, tmp_path / f"x{suffix}")) == s


def test_save_rejects_unsupported_suffix(tmp_path):
    with pytest.raises(ScenarioError, match=r"unsupported scenario file suffix '\.yaml'"):
        save_scenario(paper_scenario(), tmp_path / "s.yaml")
    assert list(tmp_path.iterdir()) == []


def test_load_defaults(tmp_path):
    path = write(
        tmp_path,
        "harbour.toml",
        "start = { x = 0.0, y = 0 }\ngoal = { x = 10.0, y = 8.0 }\n[[obstacles]]\nx = 4\ny = 3.2\n",
    )
    s = load_scenario(path)
    assert s.name == "harbour"
    assert s.start == (0.0, 0.0, 0.0)
    assert s.goal_tolerance == 1.6
    assert s.obstacles == (Obstacle(4.0, 3.2, 0.8),)


def test_load_json_without_obstacles(tmp_path):
    path = write(
        tmp_path, "open.json", json.dumps({"start": {"x": 0, "y": 0}, "goal": {"x": 5, "y": 5}})
    )
    s = load_scenario(path)
    assert s.name == "open" and s.obstacles == ()


GOOD = """name = "harbour"
start = {{ x = 0.0, y = 0.0, psi = 0.0 }}
goal = {{ x = 10.0, y = 8.0 }}
{extra}
[[obstacles]]
x = 4.0
y = 3.2

[[obstacles]]
x = 8.0
y = 1.0

[[obstacles]]
x = 2.0
y = 6.0
radius = {radius}
"""


def toml_file(tmp_path, extra="", radius="0.8") -> Path:
    return write(tmp_path, "harbour.toml", GOOD.format(extra=extra, radius=radius))


def load_error(path) -> str:
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    return str(info.value)


def test_good_file_loads(tmp_path):
    s = load_scenario(toml_file(tmp_path))
    assert s.name == "harbour" and len(s.obstacles) == 3


@pytest.mark.parametrize(
    ("radius", "message"),
    [
        ("-1.0", "obstacles[2].radius = -1.0 must be positive"),
        ("0.0", "obstacles[2].radius = 0.0 must be positive"),
        ("true", "obstacles[2].radius = True must be a number (got bool)"),
        ('"0.8"', "obstacles[2].radius = '0.8' must be a number (got str)"),
        ("nan", "obstacles[2].radius = nan must be finite"),
        ("inf", "obstacles[2].radius = inf must be finite"),
    ],
)
def test_bad_radius(tmp_path, radius, message):
    path = toml_file(tmp_path, radius=radius)
    assert load_error(path) == f"{path}: {message}"


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ("goals = 3", "unknown key 'goals' in top level (allowed: name, goal_tolerance, start"),
        ("goal_tolerance = 0.0", "goal_tolerance = 0.0 must be positive"),
        ("goal_tolerance = -2", "goal_tolerance = -2 must be positive"),
        ('goal_tolerance = "big"', "goal_tolerance = 'big' must be a number (got str)"),
    ],
)
def test_bad_top_level(tmp_path, extra, message):
    path = toml_file(tmp_path, extra=extra)
    error = load_error(path)
    assert error.startswith(f"{path}: {message}")


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("psi = 0.0", "heading = 0.0", "unknown key 'heading' in start (allowed: x, y, psi)"),
        ("x = 8.0", "x = 8.0\nr = 1.0", "unknown key 'r' in obstacles[1] (allowed: x, y, radius)"),
        ("x = 0.0, ", "", "missing required key 'x' in start"),
        ("goal = { x = 10.0, y = 8.0 }", "", "missing required key 'goal' in top level"),
        (", y = 8.0 }", " }", "missing required key 'y' in goal"),
        ("y = 3.2", "", "missing required key 'y' in obstacles[0]"),
        ("x = 10.0", "x = false", "goal.x = False must be a number (got bool)"),
        ("psi = 0.0", 'psi = "0"', "start.psi = '0' must be a number (got str)"),
        ("y = 0.0", "y = -inf", "start.y = -inf must be finite"),
        ('name = "harbour"', "name = 7", "name = 7 must be a non-empty string"),
        ("start = { x = 0.0, y = 0.0, psi = 0.0 }", "start = [0.0, 0.0]", "start = [0.0, 0.0]"),
        ("x = 10.0, y = 8.0", "x = 4.0, y = 3.0", "goal (4.0, 3.0) lies inside obstacles[0]"),
        ("x = 0.0, y = 0.0,", "x = 3.0, y = 2.5,", "start (3.0, 2.5) lies inside obstacles[0]"),
    ],
)
def test_bad_fields(tmp_path, old, new, message):
    text = GOOD.format(extra="", radius="0.8")
    assert old in text
    path = write(tmp_path, "harbour.toml", text.replace(old, new, 1))
    error = load_error(path)
    assert error.startswith(f"{path}: ")
    assert message in error


def test_goal_inside_obstacle_message_from_file(tmp_path):
    text = GOOD.format(extra="", radius="0.8").replace("x = 10.0, y = 8.0", "x = 4.0, y = 3.0")
    path = write(tmp_path, "harbour.toml", text)
    assert load_error(path).startswith(
        f"{path}: goal (4.0, 3.0) lies inside obstacles[0] (centre (4.0, 3.2), "
        "collision distance 1.6)"
    )


def test_obstacles_must_be_an_array_of_tables(tmp_path):
    path = write(
        tmp_path,
        "s.json",
        '{"start": {"x": 0, "y": 0}, "goal": {"x": 9, "y": 9}, "obstacles": {"x": 4, "y": 4}}',
    )
    assert "obstacles = {'x': 4, 'y': 4} must be an array of tables" in load_error(path)
    path = write(
        tmp_path,
        "t.json",
        '{"start": {"x": 0, "y": 0}, "goal": {"x": 9, "y": 9}, "obstacles": [[4, 4]]}',
    )
    assert "obstacles[0] = [4, 4] must be a table/object" in load_error(path)


@pytest.mark.parametrize(
    ("name", "text", "message"),
    [
        ("bad.toml", "start = { x = 0.0 \n", "malformed TOML"),
        ("bad.toml", "start = 1\nstart = 2\n", "malformed TOML"),
        ("bad.json", '{"start": {"x": 0, "y": 0},', "malformed JSON"),
        ("dup.json", '{"start": {"x": 0, "y": 0}, "start": {"x": 1, "y": 1}}', "duplicate key"),
        ("list.json", "[1, 2]", "top level = [1, 2] must be a table/object"),
        ("nan.json", '{"start": {"x": NaN, "y": 0}, "goal": {"x": 9, "y": 9}}', "start.x = nan"),
        (
            "inf.json",
            '{"start": {"x": 0, "y": 0}, "goal": {"x": Infinity, "y": 9}}',
            "goal.x = inf",
        ),
        ("str.json", '{"start": {"x": "0", "y": 0}, "goal": {"x": 9, "y": 9}}', "start.x = '0'"),
    ],
)
def test_malformed_files(tmp_path, name, text, message):
    path = write(tmp_path, name, text)
    error = load_error(path)
    assert error.startswith(f"{path}: ")
    assert message in error


def test_unreadable_files(tmp_path):
    missing = tmp_path / "nowhere.toml"
    assert load_error(missing).startswith(f"{missing}: cannot read scenario file")
    binary = tmp_path / "binary.json"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    assert load_error(binary).startswith(f"{binary}: cannot read scenario file")


def test_unsupported_suffix(tmp_path):
    path = write(tmp_path, "harbour.yaml", "start: 0")
    assert load_error(path) == (
        f"{path}: unsupported scenario file suffix '.yaml' (expected .toml or .json)"
    )


# --- resolve_scenario -------------------------------------------------------------------------


def test_resolve_named_options():
    assert resolve_scenario("paper") == paper_scenario()
    draw = resolve_scenario("random")
    assert callable(draw)
    assert draw(np.random.default_rng(9)) == random_scenario(np.random.default_rng(9))


def test_resolve_files_and_objects(tmp_path):
    s = random_scenario(np.random.default_rng(1))
    toml = save_scenario(s, tmp_path / "a.toml")
    js = save_scenario(s, tmp_path / "b.json")
    assert resolve_scenario(toml) == s
    assert resolve_scenario(str(js)) == s
    assert resolve_scenario(s) is s

    def custom(rng):
        return s

    assert resolve_scenario(custom) is custom


@pytest.mark.parametrize("spec", ["papr", "", 42, None, "harbour.yaml", Path("x.txt")])
def test_resolve_rejects_other_specs(spec):
    with pytest.raises(ScenarioError) as info:
        resolve_scenario(spec)
    message = str(info.value)
    assert repr(spec) in message
    assert all(option in message for option in ("'paper'", "'random'", ".toml", ".json"))


def test_resolve_missing_file_names_it(tmp_path):
    path = tmp_path / "gone.json"
    with pytest.raises(ScenarioError, match="gone.json: cannot read"):
        resolve_scenario(path)


# --- hostile files and coordinates outside what the FMU accepts -------------------------------


def scenario_json(start_x: str = "0", goal_x: str = "9") -> str:
    return f'{{"start": {{"x": {start_x}, "y": 0}}, "goal": {{"x": {goal_x}, "y": 9}}}}'


@pytest.mark.parametrize(
    ("name", "text", "message"),
    [
        ("big.json", scenario_json(start_x="9" * 400), "start.x = 9999"),
        ("bigger.json", scenario_json(goal_x="9" * 5000), "integer"),
        ("deep.json", "[" * 100_000 + "]" * 100_000, "nested too deeply"),
        ("deep.toml", "x = " + "[" * 100_000 + "]" * 100_000 + "\n", "nested too deeply"),
        (
            "big.toml",
            f"start = {{ x = {'9' * 400}, y = 0 }}\ngoal = {{ x = 9, y = 9 }}\n",
            "start.x = 9999",
        ),
        ("bigger.toml", f"start = {{ x = {'9' * 5000}, y = 0 }}\n", "integer"),
        ("far.json", scenario_json(start_x="2e6"), "start.x = 2000000.0 is outside"),
        ("farther.json", scenario_json(goal_x="1e300"), "goal.x = 1e+300 is outside"),
    ],
)
def test_hostile_files_are_refused_naming_the_file(tmp_path, name, text, message):
    path = write(tmp_path, name, text)
    error = load_error(path)
    assert error.startswith(f"{path}: ")
    assert message in error
    assert len(error) < 600  # the offending value is abbreviated, not echoed in full


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"start": (2e6, 0.0, 0.0)}, "start.x = 2000000.0 is outside"),
        ({"start": (0.0, -1e5 - 1, 0.0)}, "start.y = -100001.0 is outside"),
        ({"goal": (10.0, 1e300)}, "goal.y = 1e+300 is outside"),
        ({"start": (0.0, 0.0, 1e300)}, "start.psi = 1e+300 is outside"),
        ({"obstacles": (Obstacle(3e5, 0.0),)}, "obstacles[0].x = 300000.0 is outside"),
    ],
)
def test_coordinates_are_bounded(kwargs, message):
    fields = {"name": "t", "start": (0.0, 0.0, 0.0), "goal": (10.0, 8.0)} | kwargs
    with pytest.raises(ScenarioError) as info:
        Scenario(**fields)
    assert message in str(info.value) and "100000" in str(info.value)


def test_coordinates_at_the_bound_are_accepted():
    limit = 1e5
    Scenario("edge", (-limit, -limit, -limit), (limit, limit), (Obstacle(limit, -limit),))


def test_a_far_goal_in_relative_mode_is_refused_before_the_env_runs(tmp_path):
    from cdrloa.env import VesselAvoidEnv

    path = write(tmp_path, "far.json", scenario_json(goal_x="1e300"))
    with pytest.raises(ScenarioError, match=r"far\.json: goal\.x = 1e\+300 is outside"):
        VesselAvoidEnv(scenario=str(path), obs_mode="relative")


# --- certified random scenarios ---------------------------------------------------------------


def test_certified_same_seed_same_scenario():

    a = certified_random_scenario(np.random.default_rng(123))
    assert a == certified_random_scenario(np.random.default_rng(123))
    assert a.name == "certified"
    others = {certified_random_scenario(np.random.default_rng(seed)) for seed in range(20)}
    assert len(others) == 20


def test_certified_is_the_certifiable_subsequence_of_the_random_stream():
    """Candidates come from the same rng, so a certified stream skips exactly the random
    layouts the planner rejects; here a short horizon makes it reject some."""

    rng = np.random.default_rng(5)
    randoms = [random_scenario(rng) for _ in range(60)]
    kept = [s for s in randoms if plan_path(s, max_path_length=11.0).solvable]
    assert 5 < len(kept) < len(randoms)
    rng = np.random.default_rng(5)
    certified = [certified_random_scenario(rng, max_path_length=11.0) for _ in range(5)]
    assert [s.obstacles for s in certified] == [s.obstacles for s in kept[:5]]
    assert [s.goal for s in certified] == [s.goal for s in kept[:5]]


def test_certified_passes_kwargs_to_random_scenario():

    s = certified_random_scenario(
        np.random.default_rng(2), n_obstacles=(4, 4), random_heading=True, name="c"
    )
    assert len(s.obstacles) == 4 and s.start[2] != 0.0 and s.name == "c"
    assert plan_path(s).solvable


def test_certified_gives_up_naming_the_rejections():

    with pytest.raises(ScenarioError) as info:
        certified_random_scenario(np.random.default_rng(0), max_path_length=1.0, max_draws=7)
    message = str(info.value)
    assert "none of 7 candidates certified" in message and "too_long: 7" in message


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"margin": -1.0}, "margin = -1.0 must be >= 0"),
        ({"max_path_length": -2.0}, "max_path_length = -2.0 must be positive"),
        ({"max_draws": 0}, "max_draws = 0 must be a positive integer"),
    ],
)
def test_certified_rejects_bad_arguments_before_drawing(kwargs, message):

    rng = np.random.default_rng(0)
    before = rng.bit_generator.state
    with pytest.raises(ScenarioError, match=message):
        certified_random_scenario(rng, **kwargs)
    if "max_draws" not in kwargs:
        with pytest.raises(ScenarioError, match=message):
            certification_stats(rng, 3, **kwargs)
    assert rng.bit_generator.state == before


def test_certification_stats_counts_the_verdicts():

    stats = certification_stats(np.random.default_rng(5), 60, max_path_length=11.0)
    assert stats.drawn == 60
    assert stats.certified + stats.no_path + stats.too_long + stats.start_blocked == 60
    assert 0 < stats.too_long == stats.rejected < 60
    assert stats.rejection_rate == pytest.approx(stats.rejected / 60)
    assert stats.seconds > 0 and stats.ms_per_certification == 1e3 * stats.seconds / 60
    assert stats.cpu_seconds > 0 and stats.cpu_ms_per_certification > 0
    # the same draws, the same verdicts
    again = certification_stats(np.random.default_rng(5), 60, max_path_length=11.0)
    assert (again.certified, again.too_long) == (stats.certified, stats.too_long)
    # the defaults certify every default layout: it is the crowded generator that needs it
    assert certification_stats(np.random.default_rng(5), 60).rejected == 0
    with pytest.raises(ScenarioError, match="n = 0 must be a positive integer"):
        certification_stats(np.random.default_rng(5), 0)


def test_certification_stats_count_starts_inside_the_margin():
    """With start_clearance below the margin some layouts put an obstacle within the margin of
    the start: valid scenarios, refused by the certificate."""
    stats = certification_stats(
        np.random.default_rng(1),
        40,
        along=(0.0, 0.3),
        start_clearance=0.1,
        max_path_length=math.inf,
    )
    assert 0 < stats.start_blocked == stats.rejected < 40 and stats.too_long == 0


def test_resolve_certified():

    draw = resolve_scenario("certified")
    assert draw is certified_random_scenario
    assert draw(np.random.default_rng(9)) == certified_random_scenario(np.random.default_rng(9))
    with pytest.raises(ScenarioError, match="'certified'"):
        resolve_scenario("certfied")


def test_certified_scenario_sets():

    a = parse_scenarios("certified:5:7")
    assert a == parse_scenarios("certified:5:7") == certified_set(5, 7)
    assert [s.name for s in a] == [f"certified-7-{i}" for i in range(5)]
    assert a != parse_scenarios("certified:5:8")
    # the held-out stream of random:N:7, filtered (every default layout certifies)
    assert [s.obstacles for s in a] == [s.obstacles for s in random_set(5, 7)]
    assert len(parse_scenarios("certified:3")) == 3


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("certified:x", "expected certified:N or certified:N:SEED"),
        ("certified:1:2:3", "expected certified:N"),
        ("certified:0", "N must be in 1..1e6"),
        ("certified:5:-1", "SEED >= 0"),
        ("random:x", "expected random:N or random:N:SEED"),
        ("certify:5", "'certified:N[:SEED]'"),
    ],
)
def test_bad_certified_specs_are_named(spec, message):

    with pytest.raises(ScenarioError, match=re.escape(message)):
        parse_scenarios(spec)
