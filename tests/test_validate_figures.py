"""cdrloa.validate.figures: the report's PNGs from real closed-loop traces of the vessel FMU,
in display order, failures first, non-finite clearances skipped, empty input no crash."""

from __future__ import annotations

import struct
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cdrloa.cosim.trace import EpisodeTrace
from cdrloa.env.observation import ObservationConfig, apply_action, measure
from cdrloa.plant import Plant
from cdrloa.validate.closed_loop import Conditions
from cdrloa.validate.figures import (
    FIGURES,
    family_failures,
    finite_clearances,
    outcome,
    trajectory_order,
    worst_episodes,
    write_figures,
)
from cdrloa.validate.metrics import EpisodeMetrics, aggregate, episode_metrics
from cdrloa.validate.runner import RunResult
from cdrloa.world.layouts import random_scenario
from cdrloa.world.scenario import Obstacle, Scenario, paper_scenario

H = 0.5  # control interval [s]
STEPS = 50  # T_c, as the validator runs
CONFIG = ObservationConfig()
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

# fixed action sequences (see cdrloa.env.observation.ACTIONS): 0 = thrust up + port rudder, 1 = up +
# starboard, 2 = down + port, 3 = down + starboard
PORT = [0] * STEPS  # full thrust, hard to port: circles on the spot
CREEP = [2, 3] * (STEPS // 2)  # thrust down to reverse, rudder alternating: backs away slowly
# the corridor round the paper scenario's obstacles (see paper_scenario's docstring)
PAPER_DETOUR = ((5.0, -1.5), (11.5, 3.0))


def steer(waypoints=(), thrust: float = 20.0):
    """A bang-bang helmsman in the loop: rudder towards the next waypoint (then the goal),
    thrust held around ``thrust``; returns the action for (state, tau_u, goal)."""
    route = list(waypoints)

    def act(state, tau_u: float, goal) -> int:
        x, y, psi = state[:3]
        while route and np.hypot(route[0][0] - x, route[0][1] - y) < 1.5:
            route.pop(0)
        tx, ty = route[0] if route else goal
        bearing = np.arctan2(
            np.sin(np.arctan2(ty - y, tx - x) - psi), np.cos(np.arctan2(ty - y, tx - x) - psi)
        )
        port = bearing > 0
        up = tau_u < thrust
        return {(True, True): 0, (True, False): 1, (False, True): 2, (False, False): 3}[(up, port)]

    return act


def closed_loop(plant: Plant, scenario: Scenario, helm, gain: float = 0.0) -> EpisodeTrace:
    """Step the vessel FMU for STEPS control intervals, measuring as the validator does; ``helm``
    is a fixed action sequence or a function (state, tau_u, goal) -> action. ``gain`` is the
    disturbance gain (explicit: the FMU's own default is 1)."""
    obstacles = scenario.obstacle_array()
    x, y, psi = scenario.start
    state = plant.reset(
        initial_state={"x": x, "y": y, "psi": psi}, parameters={"disturbance_gain": gain}
    )
    states, actions, taus, outcomes = [np.array(state)], [], [], []

    def observe(s):
        m = measure(CONFIG, s, obstacles, scenario.goal, scenario.goal_tolerance)
        outcomes.append((m.collided, m.reached, m.min_clearance, m.distance_to_goal))

    observe(state)
    tau_u = 0.0
    for k in range(STEPS):
        a = helm[k] if isinstance(helm, list) else helm(states[-1], tau_u, scenario.goal)
        tau_u, tau_r, _ = apply_action(CONFIG, a, tau_u)
        actions.append(a)
        taus.append((tau_u, tau_r))
        state = plant.step(tau_u, tau_r)
        states.append(np.array(state))
        observe(state)
    out = np.array(outcomes, dtype=float)
    return EpisodeTrace(
        states=np.array(states),
        actions=np.array(actions, dtype=np.int64),
        taus=np.array(taus),
        collided=out[:, 0] > 0,
        reached=out[:, 1] > 0,
        min_clearance=out[:, 2],
        distance_to_goal=out[:, 3],
    )


def run_result(family: str, label: str, pairs, conditions: Conditions | None = None) -> RunResult:
    scenarios = [s for s, _ in pairs]
    traces = [t for _, t in pairs]
    episodes = [episode_metrics(t, s.name, H) for s, t in pairs]
    conditions = conditions or Conditions()
    return RunResult(family, label, conditions, scenarios, traces, episodes, aggregate(episodes))


# a straight run at x = 6 hits this; the open water one has no obstacles (clearance +inf)
BLOCKED = Scenario(
    "blocked", start=(0.0, 0.0, 0.0), goal=(14.0, 0.0), obstacles=(Obstacle(6.0, 0.3),)
)
OPEN_WATER = Scenario("open water", start=(0.0, 0.0, 0.0), goal=(9.0, 0.0))


@pytest.fixture(scope="module")
def results(vessel_fmu) -> list[RunResult]:
    plant = Plant(vessel_fmu, step_size=H)
    try:
        randoms = [random_scenario(np.random.default_rng(k), name=f"random-{k}") for k in range(4)]
        nominal = [
            (paper_scenario(), closed_loop(plant, paper_scenario(), steer())),
            (paper_scenario(), closed_loop(plant, paper_scenario(), steer(PAPER_DETOUR))),
            (paper_scenario(), closed_loop(plant, paper_scenario(), PORT)),
            (BLOCKED, closed_loop(plant, BLOCKED, steer())),
            (OPEN_WATER, closed_loop(plant, OPEN_WATER, steer())),
            (OPEN_WATER, closed_loop(plant, OPEN_WATER, CREEP)),
            *((s, closed_loop(plant, s, steer())) for s in randoms),
            (randoms[0], closed_loop(plant, randoms[0], CREEP)),
        ]
        paper = [(paper_scenario(), closed_loop(plant, paper_scenario(), steer(PAPER_DETOUR)))]
        gusty = [(s, closed_loop(plant, s, steer(), gain=1.0)) for s in randoms[:3]]
        detour = closed_loop(plant, paper_scenario(), steer(PAPER_DETOUR), gain=1.0)
        gusty.append((paper_scenario(), detour))
    finally:
        plant.close()
    return [
        run_result("nominal", "nominal", nominal),
        run_result("paper", "paper scenario", paper),
        run_result("disturbance", "gain 1", gusty, Conditions(disturbance_gain=1.0)),
    ]


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def test_the_traces_cover_every_outcome(results):
    kinds = [outcome(e) for e in results[0].episodes]
    assert {"collision", "timeout", "success"} <= set(kinds), kinds
    assert any(np.isinf(e.min_clearance) for e in results[0].episodes)


def test_writes_every_figure_as_a_valid_png_in_display_order(results, tmp_path):
    written = write_figures(tmp_path, results)
    assert list(written) == list(FIGURES)
    assert list(written) == [
        "Trajectories (failures first)",
        "Failures in the robustness families",
        "Success and collision by family",
        "Minimum clearance",
        "Controls of the worst episodes",
    ]
    for title, path in written.items():
        assert path.parent == tmp_path and path.name == FIGURES[title]
        width, height = png_size(path)
        assert 400 <= width <= 4000 and 250 <= height <= 4000, (title, width, height)
        assert path.stat().st_size > 20_000, title  # drawn, not a blank canvas
        with Image.open(path) as image:
            image.verify()
        with Image.open(path) as image:
            pixels = np.asarray(image.convert("RGB"))
        assert len(np.unique(pixels[::3, ::3].reshape(-1, 3), axis=0)) > 50, title
    assert not list(tmp_path.glob(".*.tmp"))  # atomic writes leave no temp files


def test_trajectory_grid_puts_failures_first(results):
    episodes = results[0].episodes
    order = trajectory_order(episodes)
    assert sorted(order) == list(range(len(episodes)))
    ranks = [("collision", "timeout", "success").index(outcome(episodes[i])) for i in order]
    assert ranks == sorted(ranks)
    collisions = [episodes[i].min_clearance for i in order if episodes[i].collision]
    assert collisions == sorted(collisions)  # deepest first


def test_ordering_on_constructed_metrics():
    def ep(name, *, success=False, collision=False, clearance=1.0, final=5.0):
        return EpisodeMetrics(
            name,
            success,
            collision,
            not (success or collision),
            np.nan,
            10.0,
            clearance,
            final,
            0.0,
            0.0,
            50,
        )

    episodes = [
        ep("ok far", success=True, clearance=2.0),
        ep("timeout near", final=3.0),
        ep("hit", collision=True, clearance=-0.1),
        ep("ok close", success=True, clearance=0.2),
        ep("hit deep", collision=True, clearance=-0.9),
        ep("timeout far", final=9.0, clearance=np.inf),
        ep("ok open", success=True, clearance=np.inf),
    ]
    names = [episodes[i].scenario for i in trajectory_order(episodes)]
    assert names == [
        "hit deep",
        "hit",
        "timeout far",
        "timeout near",
        "ok close",
        "ok far",
        "ok open",
    ]
    worst = [episodes[i].scenario for i in worst_episodes(episodes, 3)]
    assert worst == ["hit deep", "hit", "ok close"]
    assert worst_episodes(episodes, 0) == []


def test_non_finite_clearances_are_skipped(results, tmp_path):
    values, skipped = finite_clearances(results[0].episodes)
    assert skipped == 2  # the two open-water episodes
    assert len(values) == len(results[0].episodes) - 2 and np.isfinite(values).all()

    # only obstacle-free episodes: nothing to histogram, the figure is skipped, the rest drawn
    open_water = [i for i, s in enumerate(results[0].scenarios) if not s.obstacles]
    only = _subset(results[0], open_water)
    written = write_figures(tmp_path, [only])
    assert "Minimum clearance" not in written
    assert not (tmp_path / FIGURES["Minimum clearance"]).exists()
    # one run, no robustness family: no family-failure figure either
    skipped = ("Minimum clearance", "Failures in the robustness families")
    assert list(written) == [t for t in FIGURES if t not in skipped]


def test_empty_inputs_draw_nothing(results, tmp_path):
    assert write_figures(tmp_path, []) == {}
    empty = run_result("nominal", "nominal", [])
    assert write_figures(tmp_path, [empty]) == {}
    assert list(tmp_path.iterdir()) == []
    # an empty nominal run next to a real one: only the per-run figures that have data
    written = write_figures(tmp_path, [empty, results[1]])
    assert list(written) == ["Success and collision by family", "Minimum clearance"]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in written.values())


def test_limits_and_parameters(results, tmp_path):
    written = write_figures(tmp_path, results[:1], max_trajectories=0, worst=0)
    assert list(written) == ["Success and collision by family", "Minimum clearance"]
    written = write_figures(
        tmp_path, results[:1], max_trajectories=1, worst=1, control_interval=0.1
    )
    assert list(written) == [t for t in FIGURES if t != "Failures in the robustness families"]
    with pytest.raises(ValueError, match="control_interval"):
        write_figures(tmp_path, results, control_interval=0.0)


def test_a_thousand_episodes_draw_in_seconds(results, tmp_path):
    nominal = results[0]
    n = len(nominal.episodes)
    many = _subset(nominal, [k % n for k in range(1000)])
    start = time.perf_counter()
    written = write_figures(tmp_path, [many, *results[1:]])
    elapsed = time.perf_counter() - start
    assert list(written) == list(FIGURES)
    assert elapsed < 20.0, f"{elapsed:.1f} s"  # a few seconds on a laptop; slack for CI


def _subset(run: RunResult, indices: list[int]) -> RunResult:
    episodes = [run.episodes[i] for i in indices]
    return replace(
        run,
        scenarios=[run.scenarios[i] for i in indices],
        traces=[run.traces[i] for i in indices],
        episodes=episodes,
        summary=aggregate(episodes),
    )


def test_failing_family_episodes_are_drawn_from_every_failing_run(results, tmp_path):
    """Issue 27 item 19: the failures of the robustness families are shown, not only the
    nominal run's; round robin so that every failing run has panels, collisions first."""
    nominal = results[0]
    failing = [i for i, e in enumerate(nominal.episodes) if not e.success]
    family_a = replace(nominal, family="start", label="start noise")
    family_b = replace(nominal, family="delay", label="actuation delay 0.5 s")
    chosen = family_failures([family_a, family_b], 4)
    assert [r for r, _ in chosen] == [0, 1, 0, 1]
    assert all(i in failing for _, i in chosen)
    first = nominal.episodes[chosen[0][1]]
    assert first.collision or not any(nominal.episodes[i].collision for i in failing)
    written = write_figures(tmp_path, [nominal, family_a, family_b])
    assert "Failures in the robustness families" in written
    png_size(written["Failures in the robustness families"])
    all_good = _subset(nominal, [i for i, e in enumerate(nominal.episodes) if e.success])
    assert family_failures([all_good], 4) == []
