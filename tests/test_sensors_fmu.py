"""Sensors.fmu (FMI 2.0 and 3.0, paper and relative mode): the sonar and goal geometry as a
co-simulation FMU, driven through the generic FMU wrapper (real FMUs, no mocks) against the
Python reference, ``observation.measure``.

The C geometry is meant to be bit for bit the Python one; the equality tests compare bit
patterns. One rounding of the reference belongs to the platform rather than to numpy: the
beam projections ``dirs @ rel.T`` go through BLAS, and the C reproduces OpenBLAS's x86-64 FMA
kernels. Where numpy's BLAS rounds differently (``_blas_rounds_like_the_fmu``), the ranges are
compared within a tolerance instead."""

from __future__ import annotations

import math
import re
import zipfile
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from fmi_raw import ERROR, OK, RawFmu
from fmpy import read_model_description, simulate_fmu
from fmpy.validation import validate_fmu
from fmu_rebuild import rebuild_from_sources

from cdrloa.cosim.sensors_fmu import (
    INPUTS,
    SensorsFMUError,
    build_sensors_fmu,
    output_names,
    outputs_of,
    sensor_parameters,
)
from cdrloa.env.observation import ObservationConfig, measure
from cdrloa.fmi.fmu import FMU, FMUError, FMUInputError
from cdrloa.world.layouts import random_scenario
from cdrloa.world.scenario import Scenario, paper_scenario

MAX = 16
CONFIGS = {
    "paper": ObservationConfig(obs_mode="paper"),
    "relative": ObservationConfig(obs_mode="relative"),
}
VERSIONS = (2, 3)
SOURCES = ("sensors_binding.c", "sensors_geometry.c", "sensors_geometry.h", "sensors_config.h")
RANGE_TOLERANCE = 1e-9  # only where BLAS rounds differently: near-tangent beams amplify 1 ulp


@pytest.fixture(scope="module")
def sensors_fmus(tmp_path_factory) -> dict[tuple[str, int], Path]:
    out = tmp_path_factory.mktemp("sensors")
    return {
        (mode, v): build_sensors_fmu(out / f"{mode}{v}" / "Sensors.fmu", config, v, MAX)
        for mode, config in CONFIGS.items()
        for v in VERSIONS
    }


@pytest.fixture(
    params=[(m, v) for m in CONFIGS for v in VERSIONS], ids=lambda p: f"{p[0]}-fmi{p[1]}"
)
def case(request, sensors_fmus):
    """(config, path) of each mode and FMI version in turn."""
    mode, version = request.param
    return CONFIGS[mode], sensors_fmus[mode, version]


# --- the reference ------------------------------------------------------------------------


def _fma(a: float, b: float, c: float) -> float:
    return float(Fraction(a) * Fraction(b) + Fraction(c))  # exact, then rounded once


def _blas_rounds_like_the_fmu() -> bool:
    """Whether numpy's BLAS rounds the 2-term beam projections as sensors_geometry.c's
    beam_projection does (OpenBLAS on x86-64 with FMA: gemm fuses the second product, gemv the
    first)."""
    rng = np.random.default_rng(0)
    dirs, rel = rng.uniform(-1, 1, (16, 2)), rng.uniform(-9, 9, (5, 2))
    gemm = dirs @ rel.T
    gemv = dirs @ rel[:1].T
    return all(
        gemm[k, n] == _fma(dirs[k, 1], rel[n, 1], dirs[k, 0] * rel[n, 0])
        and gemv[k, 0] == _fma(dirs[k, 0], rel[0, 0], dirs[k, 1] * rel[0, 1])
        for k in range(16)
        for n in range(5)
    )


BITWISE = _blas_rounds_like_the_fmu()


def _expected(config: ObservationConfig, scenario: Scenario, pose) -> np.ndarray:
    m = measure(
        config,
        (*pose, 0.0, 0.0, 0.0),
        scenario.obstacle_array(),
        scenario.goal,
        scenario.goal_tolerance,
    )
    return outputs_of(config, m)


def _mismatch(config, got: np.ndarray, want: np.ndarray) -> float:
    """0 when equal (bit patterns; the ranges within RANGE_TOLERANCE where BLAS differs), else
    the largest absolute difference (inf for a differing non-finite value)."""
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    same = got.view(np.int64) == want.view(np.int64)
    if not BITWISE and config.obs_mode == "relative":
        names = output_names(config)
        ranges = np.array([n.startswith("range_") for n in names])
        same |= ranges & (np.abs(got - want) <= RANGE_TOLERANCE)
    if same.all():
        return 0.0
    with np.errstate(invalid="ignore"):
        diff = np.abs(got[~same] - want[~same])
    return float(np.nanmax(np.where(np.isnan(diff), np.inf, diff)))


# --- scenarios and poses -------------------------------------------------------------------


def _scenarios() -> list[Scenario]:
    """The paper scenario and random layouts: default ones, single obstacles (numpy's gemv
    path), crowded overlapping ones and empty ones."""
    crowded = dict(n_obstacles=(5, 8), min_gap=-1.0, lateral=6.0)
    layouts = [dict(), dict(n_obstacles=(1, 1)), crowded, dict(n_obstacles=(0, 0))]
    scenarios = [paper_scenario()]
    for seed in range(40):
        kwargs = layouts[seed % len(layouts)]
        scenarios.append(
            random_scenario(np.random.default_rng(seed), random_heading=True, **kwargs)
        )
    return scenarios


def _poses(scenario: Scenario, rng: np.random.Generator, n: int) -> np.ndarray:
    """Around the obstacles (inside them, on their rims, within sonar reach), near the goal and
    anywhere on the map; headings on any branch."""
    obstacles = scenario.obstacle_array()
    goal = np.asarray(scenario.goal)
    poses = np.empty((n, 3))
    for i in range(n):
        kind = rng.integers(0 if len(obstacles) else 1, 3)
        if kind == 0:
            ox, oy, r = obstacles[rng.integers(len(obstacles))]
            centre, reach = np.array((ox, oy)), rng.uniform(0.0, 2.0 * r + 4.0)
        elif kind == 1:
            centre, reach = goal, rng.uniform(0.0, 2.0 * scenario.goal_tolerance)
        else:
            centre, reach = goal / 2.0, rng.uniform(0.0, 0.75 * np.hypot(*goal) + 4.0)
        angle = rng.uniform(-math.pi, math.pi)
        poses[i] = (
            *(centre + reach * np.array((math.cos(angle), math.sin(angle)))),
            rng.uniform(-4.0 * math.pi, 4.0 * math.pi),
        )
    return poses


def _sensors(path: Path, scenario: Scenario | None = None, name: str = "sensors") -> FMU:
    fmu = FMU(path, instance_name=name)
    if scenario is not None:
        fmu.set_parameters(sensor_parameters(scenario, MAX))
    fmu.reset()
    return fmu


def _read(fmu: FMU, pose) -> np.ndarray:
    fmu.set_values(dict(zip(INPUTS, (float(p) for p in pose), strict=True)))
    return np.array([fmu.get_value(n) for n in _outputs(fmu)])


def _outputs(fmu: FMU) -> list[str]:
    return [n for n, v in fmu.variables.items() if v.causality == "output"]


# --- the model description -------------------------------------------------------------------


def test_fmus_validate_and_ship_their_sources(case):
    config, path = case
    assert validate_fmu(str(path)) == []
    md = read_model_description(str(path))
    assert (md.modelName, md.coSimulation.modelIdentifier) == ("CDRLOA.Sensors", "Sensors")
    with zipfile.ZipFile(path) as z:
        shipped = {n.removeprefix("sources/") for n in z.namelist() if n.startswith("sources/")}
    assert {*SOURCES, "glue.c", "glue.h", "model_interface.h"} <= shipped
    if md.fmiVersion.startswith("3"):
        fileset = md.buildConfigurations[0].sourceFileSets[0]
        assert set(fileset.sourceFiles) == {"glue.c", "fmi3Functions.c", *SOURCES[:2]}
        assert fileset.preprocessorDefinitions == []  # everything is in sensors_config.h


def test_variables_are_the_contract(case):
    config, path = case
    md = read_model_description(str(path))
    by_causality: dict[str, list[str]] = {}
    for v in md.modelVariables:
        by_causality.setdefault(v.causality, []).append(v.name)
        assert v.type in ("Real", "Float64")
    slots = [f"obstacle_{k}_{c}" for k in range(MAX) for c in "xyr"]
    # FMI 2 descriptions leave the optional independent variable out (tools/describe.c)
    independent = {"independent": ["time"]} if md.fmiVersion.startswith("3") else {}
    assert by_causality == {
        **independent,
        "input": ["x", "y", "psi"],
        "output": list(output_names(config)),
        "parameter": ["goal_x", "goal_y", "goal_tolerance", "n_obstacles", *slots],
    }
    if config.obs_mode == "relative":
        assert output_names(config)[:3] == ("goal_distance", "goal_bearing", "range_0")
        assert output_names(config)[-5] == f"range_{config.n_beams - 1}"
    variables = {v.name: v for v in md.modelVariables}
    for name in output_names(config):
        assert (variables[name].initial, variables[name].start) == ("calculated", None)
    for name in by_causality["parameter"]:
        assert (variables[name].variability, variables[name].initial) == ("fixed", "exact")
    assert float(variables["goal_tolerance"].start) == 1.6
    assert float(variables["obstacle_15_r"].start) == 0.8
    assert (float(variables["n_obstacles"].min), float(variables["n_obstacles"].max)) == (0, MAX)


def test_outputs_depend_on_the_three_inputs(case):
    _, path = case
    md = read_model_description(str(path))
    pose = [v for v in md.modelVariables if v.name in INPUTS]
    assert [u.variable.name for u in md.outputs] == [
        v.name for v in md.modelVariables if v.causality == "output"
    ]
    for unknown in md.outputs:
        assert unknown.dependencies == pose and unknown.dependenciesKind is None
    for unknown in md.initialUnknowns:  # at initialisation: on the parameters too (all knowns)
        assert unknown.dependencies is None


def test_vessel_description_declares_no_dependencies(vessel_fmu):
    """The other models have no evaluate callback: their descriptions are unchanged."""
    with zipfile.ZipFile(vessel_fmu) as z:
        assert b"dependencies" not in z.read("modelDescription.xml")


# --- equality with observation.measure ---------------------------------------------------


def test_outputs_equal_observation_measure(case):
    """~4000 poses per mode and FMI version, around 41 scenarios, compared bit for bit."""
    config, path = case
    rng = np.random.default_rng(7)
    seen = {"collided": 0, "reached": 0, "sigma": 0, "hit": 0, "miss": 0}
    worst, poses_checked = 0.0, 0
    with FMU(path, instance_name="equality") as fmu:
        pose_port, out_port = fmu.port(INPUTS), fmu.port(output_names(config))
        for scenario in _scenarios():
            fmu.set_parameters(sensor_parameters(scenario, MAX))
            fmu.reset()
            for pose in _poses(scenario, rng, 100):
                pose_port.values[:] = pose
                fmu.set(pose_port)
                got, want = fmu.get(out_port), _expected(config, scenario, pose)
                worst = max(worst, _mismatch(config, got, want))
                poses_checked += 1
                seen["collided"] += want[-2] == 1.0
                seen["reached"] += want[-1] == 1.0
                if config.obs_mode == "paper":
                    seen["sigma"] += want[0] == 1.0
                else:
                    ranges = want[2 : 2 + config.n_beams]
                    seen["hit"] += np.count_nonzero(ranges < config.sonar_range)
                    seen["miss"] += np.count_nonzero(ranges == config.sonar_range)
    assert poses_checked == 41 * 100
    assert worst == 0.0, f"worst difference {worst} over {poses_checked} poses"
    # the poses exercised every branch
    assert seen["collided"] > 100 and seen["reached"] > 100
    assert seen["sigma"] > 1000 if config.obs_mode == "paper" else seen["hit"] > 5000
    assert config.obs_mode == "paper" or seen["miss"] > 10_000


def test_defaults_are_the_paper_scenario(case):
    config, path = case
    rng = np.random.default_rng(3)
    with _sensors(path) as fmu:
        for pose in _poses(paper_scenario(), rng, 50):
            assert (
                _mismatch(config, _read(fmu, pose), _expected(config, paper_scenario(), pose)) == 0
            )


@pytest.mark.parametrize("n", [0, 1, MAX])
def test_zero_one_and_max_obstacles(case, n):
    config, path = case
    rng = np.random.default_rng(n)
    centres = rng.uniform(-6.0, 6.0, (n, 2))
    scenario = Scenario(
        name=f"{n} obstacles",
        start=(20.0, 20.0, 0.0),
        goal=(-20.0, 20.0),
        obstacles=tuple((x, y, float(rng.uniform(0.3, 1.5))) for x, y in centres),
    )
    with _sensors(path, scenario) as fmu:
        for pose in rng.uniform(-8.0, 8.0, (300, 3)):
            got = _read(fmu, pose)
            assert _mismatch(config, got, _expected(config, scenario, pose)) == 0
    if n == 0:
        values = dict(zip(output_names(config), got, strict=True))
        assert values["min_clearance"] == math.inf  # as measure; FMI and fmpy carry it
        assert values["collided"] == 0.0 and values.get("sigma", 0.0) == 0.0
        ranges = [v for name, v in values.items() if name.startswith("range_")]
        assert ranges == [config.sonar_range] * (config.n_beams if ranges else 0)


def test_only_the_first_n_obstacles_count(sensors_fmus):
    config, path = CONFIGS["relative"], sensors_fmus["relative", 2]
    scenario = paper_scenario()
    params = sensor_parameters(scenario, MAX) | {
        "obstacle_3_x": 0.5,
        "obstacle_3_y": 0.0,
        "obstacle_3_r": 0.0,
    }
    with FMU(path, parameters=params) as fmu:
        fmu.reset()  # the zero radius of slot 3 is fine: only slots 0..2 count
        assert (
            _mismatch(config, _read(fmu, (0.0, 0.0, 0.3)), _expected(config, scenario, (0, 0, 0.3)))
            == 0
        )


# --- direct feedthrough ------------------------------------------------------------------


@pytest.mark.parametrize("version", VERSIONS)
def test_outputs_follow_the_pose_without_a_step(sensors_fmus, version):
    config, path = CONFIGS["relative"], sensors_fmus["relative", version]
    scenario = paper_scenario()
    with _sensors(path, scenario) as fmu:
        pose_port, out_port = fmu.port(INPUTS), fmu.port(output_names(config))
        first, second = (3.0, 3.0, 0.5), (8.0, 6.0, -2.0)
        for pose in (first, second, first):  # set, get, set, get: no doStep in between
            pose_port.values[:] = pose
            fmu.set(pose_port)
            assert _mismatch(config, fmu.get(out_port), _expected(config, scenario, pose)) == 0
        before = fmu.get(out_port).copy()
        fmu.do_step(0.5)  # a step changes nothing: no state
        assert np.array_equal(fmu.get(out_port), before)
        assert fmu.time == 0.5
        pose_port.values[:] = second
        fmu.set(pose_port)
        assert _mismatch(config, fmu.get(out_port), _expected(config, scenario, second)) == 0


@pytest.mark.parametrize("version", VERSIONS)
def test_outputs_are_computed_in_initialization_mode(sensors_fmus, version):
    """A get in Initialization Mode computes the outputs from the pose and parameters set so
    far (the evaluate callback runs before initialize); a bad parameter set is an Error there
    too, and setting a good one repairs it."""
    config, path = CONFIGS["paper"], sensors_fmus["paper", version]
    raw = RawFmu(path)
    try:
        assert raw.instantiate()
        assert raw.set({"x": 4.0, "y": 1.0, "psi": 0.0, "n_obstacles": 2.5}) == OK
        assert raw.enter_init() == OK
        assert raw.get(["sigma"])[0] == ERROR
        assert "cannot compute the outputs: n_obstacles = 2.5 must be an integer" in (
            raw.last_message()
        )
        assert raw.set({"n_obstacles": 1.0}) == OK
        status, values = raw.get(list(output_names(config)))
        scenario = Scenario("one", (0.0, 0.0, 0.0), (10.0, 8.0), ((4.0, 3.2, 0.8),))
        assert (
            status == OK and _mismatch(config, values, _expected(config, scenario, (4, 1, 0))) == 0
        )
        assert raw.exit_init() == OK
        assert raw.set({"x": 20.0}) == OK
        status, values = raw.get(list(output_names(config)))
        assert status == OK
        assert _mismatch(config, values, _expected(config, scenario, (20, 1, 0))) == 0
        raw.free_instance()
    finally:
        raw.close()


def test_vessel_and_sensors_fmus_close_the_loop_like_measure(sensors_fmus, vessel_fmu):
    """Gauss–Seidel at each communication point: the vessel's pose -> Sensors.fmu (read before
    its doStep) gives what measure() gives for the vessel's state, along a turning run."""
    config, path = CONFIGS["relative"], sensors_fmus["relative", 2]
    scenario = paper_scenario()
    with FMU(vessel_fmu, instance_name="vessel") as vessel, _sensors(path, scenario) as sensors:
        state_port = vessel.port(("x", "y", "psi", "u", "v", "r"))
        pose_port, out_port = sensors.port(INPUTS), sensors.port(output_names(config))
        vessel.reset({"tau_u": 12.0, "tau_r": 1.0, "x": 2.0, "y": 1.0})
        hits = 0
        for _ in range(60):
            state = vessel.get(state_port).copy()
            pose_port.values[:] = state[:3]
            sensors.set(pose_port)
            got = sensors.get(out_port)
            m = measure(
                config, state, scenario.obstacle_array(), scenario.goal, scenario.goal_tolerance
            )
            assert _mismatch(config, got, outputs_of(config, m)) == 0
            hits += np.count_nonzero(m.sensors[5:] < config.sonar_range)
            sensors.do_step(0.5)
            vessel.do_step(0.5)
    assert hits > 50  # the run passed obstacles


def test_fmpy_simulation_carries_an_infinite_clearance(sensors_fmus):
    result = simulate_fmu(
        str(sensors_fmus["paper", 3]),
        stop_time=1.0,
        output_interval=0.5,
        start_values={"n_obstacles": 0.0, "x": 1.0, "y": 2.0},
    )
    assert np.all(np.isinf(result["min_clearance"])) and np.all(result["sigma"] == 0.0)
    assert np.all(result["distance_to_goal"] == math.hypot(9.0, 6.0))


# --- bad parameters and inputs -----------------------------------------------------------


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize(
    ("values", "error", "message"),
    [
        (
            {"n_obstacles": 2.5},
            FMUError,
            "ExitInitializationMode: invalid parameters: n_obstacles = 2.5 must be an integer in"
            " [0, 16]",
        ),
        ({"n_obstacles": MAX + 1.0}, FMUInputError, "n_obstacles = 17 is out of range [0, 16]"),
        ({"n_obstacles": -1.0}, FMUInputError, "n_obstacles = -1 is out of range [0, 16]"),
        ({"obstacle_2_r": -0.5}, FMUInputError, "obstacle_2_r = -0.5 is out of range [0, 1e+06]"),
        (
            {"obstacle_2_r": 0.0},
            FMUError,
            "invalid parameters: obstacle_2_r = 0 must be positive (slot 2 of n_obstacles = 3)",
        ),
        ({"goal_tolerance": 0.0}, FMUError, "goal_tolerance = 0 must be positive"),
        ({"x": math.nan}, FMUInputError, "x = nan is not a finite number"),
        ({"psi": math.inf}, FMUInputError, "psi = inf is not a finite number"),
        ({"y": 2e6}, FMUInputError, "y = 2e+06 is out of range [-1e+06, 1e+06]"),
        ({"min_clearance": 1.0}, FMUError, "min_clearance (value reference 6) is calculated"),
    ],
)
def test_bad_values_are_errors_and_the_instance_stays_usable(
    sensors_fmus, version, values, error, message
):
    path = sensors_fmus["paper", version]
    pose = (4.5, 1.5, 0.2)
    with _sensors(path, name="bad") as fmu:
        reference = _read(fmu, pose)
        with pytest.raises(error, match=_literal(message)):
            fmu.reset(values)  # sets them before initialisation, as a master would
        fmu.reset()
        assert np.array_equal(_read(fmu, pose), reference)
        if next(iter(values)) in INPUTS:  # inputs are rejected in Step Mode as well
            with pytest.raises(error, match=_literal(message)):
                fmu.set_values(values)
            assert np.array_equal(_read(fmu, pose), reference)


def _literal(text: str) -> str:
    return re.escape(text)


# --- building ------------------------------------------------------------------------------


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("mode", sorted(CONFIGS))
def test_rebuild_from_sources_gives_identical_outputs(sensors_fmus, mode, version, tmp_path):
    path = sensors_fmus[mode, version]
    rebuilt = rebuild_from_sources(path, tmp_path)
    assert validate_fmu(str(rebuilt)) == []
    scenario = random_scenario(np.random.default_rng(11), random_heading=True)
    poses = _poses(scenario, np.random.default_rng(12), 500)
    with _sensors(path, scenario, "original") as a, _sensors(rebuilt, scenario, "rebuilt") as b:
        for pose in poses:
            assert _read(a, pose).tobytes() == _read(b, pose).tobytes()


def test_other_configurations_build_and_match(tmp_path):
    """Any beam count and sonar range, fewer obstacle slots; the token follows the config."""
    config = ObservationConfig(obs_mode="relative", n_beams=5, sonar_range=4.25)
    path = build_sensors_fmu(tmp_path / "Sensors.fmu", config, 3, max_obstacles=4)
    md = read_model_description(str(path))
    other = ObservationConfig(obs_mode="relative", n_beams=6)
    other_md = read_model_description(str(build_sensors_fmu(tmp_path / "Other.fmu", other, 3, 4)))
    assert md.guid != other_md.guid
    names = [v.name for v in md.modelVariables]
    assert "range_4" in names and "range_5" not in names and "obstacle_4_x" not in names
    scenario = random_scenario(np.random.default_rng(5), n_obstacles=(4, 4))
    with FMU(path, parameters=sensor_parameters(scenario, 4)) as fmu:
        fmu.reset()
        for pose in _poses(scenario, np.random.default_rng(6), 300):
            assert _mismatch(config, _read(fmu, pose), _expected(config, scenario, pose)) == 0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"config": "relative"}, "config must be an ObservationConfig, got str"),
        ({"fmi_version": 1}, "fmi_version = 1 must be 2 or 3"),
        ({"max_obstacles": 0}, "max_obstacles = 0 must be an integer in [1, 1024]"),
        ({"max_obstacles": 2.0}, "max_obstacles = 2.0 must be an integer in [1, 1024]"),
    ],
)
def test_bad_build_arguments_are_named(tmp_path, kwargs, message):
    args = {"output": tmp_path / "Sensors.fmu", "config": CONFIGS["paper"], **kwargs}
    with pytest.raises(SensorsFMUError, match=_literal(message)):
        build_sensors_fmu(**args)
    assert list(tmp_path.iterdir()) == []


def test_a_scenario_with_too_many_obstacles_is_refused():
    scenario = random_scenario(np.random.default_rng(0), n_obstacles=(3, 3))
    with pytest.raises(ValueError, match="has 3 obstacles; this Sensors.fmu has max_obstacles = 2"):
        sensor_parameters(scenario, 2)
