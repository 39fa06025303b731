"""The FMU-only closed loop (Vessel.fmu -> Sensors.fmu -> Controller.fmu -> Vessel.fmu):
our co-simulation master in both coupling orders against the training environment +
onnxruntime, the SSP file, and that file run in libcosim and in fmpy.ssp."""

from __future__ import annotations

import math
import re
import subprocess
import sys
import zipfile
from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import cdrloa  # noqa: F401  (registers the environment)
from cdrloa.cosim.master import ClosedLoopSystem, CosimError
from cdrloa.cosim.sensors_fmu import build_sensors_fmu
from cdrloa.cosim.ssp import (
    SSD_NAME,
    SSPError,
    read_ssd,
    run_ssp_fmpy,
    run_ssp_libcosim,
    validate_ssd,
    write_ssp,
)
from cdrloa.cosim.trace import EpisodeTrace
from cdrloa.env.observation import apply_action
from cdrloa.export import export
from cdrloa.fmi.fmu import FMU
from cdrloa.policy.onnx_policy import OnnxPolicy
from cdrloa.world.layouts import random_scenario
from cdrloa.world.scenario import Obstacle, Scenario, paper_scenario

RUNS_DIR = Path(__file__).resolve().parent / "data" / "runs"  # tests/data/make_fixtures.py
RUNS = {"paper": RUNS_DIR / "paper", "relative": RUNS_DIR / "relative"}
FIELDS = ("states", "actions", "taus", "collided", "reached", "min_clearance", "distance_to_goal")
# the paper scenario, started off the origin so that a lost start value would show
OFF_ORIGIN = replace(paper_scenario(), name="paper-off-origin", start=(0.5, -0.4, 0.3))


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> dict:
    return {
        mode: export(run, tmp_path_factory.mktemp(f"cosim-{mode}"), fmu_versions=(2,))
        for mode, run in RUNS.items()
    }


@pytest.fixture(scope="module")
def sensors_fmus(exported, tmp_path_factory) -> dict:
    out = {}
    for mode, result in exported.items():
        path = tmp_path_factory.mktemp(f"sensors-{mode}") / "Sensors.fmu"
        out[mode] = build_sensors_fmu(path, result.metadata.observation_config())
    return out


@pytest.fixture(scope="module")
def systems(exported, sensors_fmus, vessel_fmu):
    made = {
        mode: ClosedLoopSystem(vessel_fmu, sensors_fmus[mode], r.fmus[2], r.metadata)
        for mode, r in exported.items()
    }
    yield made
    for system in made.values():
        system.close()


def _env_episode(vessel_fmu, result, mode, disturbance, seed) -> tuple[Scenario, EpisodeTrace]:
    """One episode of the training environment driven by the onnxruntime policy."""
    env = gym.make(
        "cdrloa/VesselAvoid-v0",
        scenario="paper" if mode == "paper" else "random",
        obs_mode=mode,
        disturbance=disturbance,
        reward="basic",
        fmu_path=str(vessel_fmu),
    )
    policy, inner = OnnxPolicy(result.onnx_path), env.unwrapped
    obs, info = env.reset(seed=seed)
    states, actions, taus, infos = [inner.plant.state.copy()], [], [], [info]
    done = False
    while not done:
        actions.append(policy(obs))
        obs, _, terminated, truncated, info = env.step(actions[-1])
        states.append(inner.plant.state.copy())
        taus.append((info["tau_u"], info["tau_r"]))
        infos.append(info)
        done = terminated or truncated
    scenario = inner.scenario
    env.close()
    trace = EpisodeTrace(
        states=np.array(states),
        actions=np.array(actions),
        taus=np.array(taus),
        collided=np.array([i["collided"] for i in infos]),
        reached=np.array([i["reached"] for i in infos]),
        min_clearance=np.array([i["min_clearance"] for i in infos]),
        distance_to_goal=np.array([i["distance_to_goal"] for i in infos]),
    )
    return scenario, trace


def _assert_same(a: EpisodeTrace, b: EpisodeTrace) -> None:
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape, name
        assert np.array_equal(x, y), f"{name} differs: max |diff| {np.max(np.abs(x - y))}"


# --- Gauss–Seidel: the training environment exactly -------------------------------------


@pytest.mark.parametrize(
    ("mode", "disturbance", "seeds"),
    [("paper", False, [0]), ("paper", True, [0]), ("relative", False, [0, 1, 2, 3])],
    ids=["paper-calm", "paper-disturbed", "relative-random"],
)
def test_gauss_seidel_reproduces_the_env_bitwise(
    exported, systems, vessel_fmu, mode, disturbance, seeds
):
    system = systems[mode]
    counts = set()
    for seed in seeds:  # one system for every episode: instantiated once, reset per episode
        scenario, expected = _env_episode(vessel_fmu, exported[mode], mode, disturbance, seed)
        counts.add(len(scenario.obstacles))
        trace = system.run_episode(scenario, disturbance_gain=float(disturbance))
        assert trace.order == "gauss-seidel"
        _assert_same(trace, expected)
    if mode == "relative":
        assert len(counts) > 1  # the obstacle slots are re-parametrised between episodes


def test_episodes_do_not_leak_into_each_other(systems):
    system = systems["relative"]
    many, few = (
        random_scenario(np.random.default_rng(s), n_obstacles=(n, n)) for s, n in ((1, 5), (2, 2))
    )
    first = system.run_episode(few, disturbance_gain=0.0)
    system.run_episode(many, disturbance_gain=1.0, order="jacobi")
    _assert_same(system.run_episode(few, disturbance_gain=0.0), first)


# --- Jacobi: one sample of delay per hop --------------------------------------------------


@pytest.mark.parametrize("mode", ["paper", "relative"])
def test_jacobi_applies_each_command_one_sample_late(systems, mode):
    system = systems[mode]
    scenario = paper_scenario() if mode == "paper" else random_scenario(np.random.default_rng(3))
    gs = system.run_episode(scenario, disturbance_gain=1.0)
    jac = system.run_episode(scenario, disturbance_gain=1.0, order="jacobi")
    assert jac.order == "jacobi"
    # at t = 0 the initial outputs are propagated: the first decision sees the true start
    assert jac.actions[0] == gs.actions[0]
    # the vessel applies the controller's initial outputs first, then each decision one later
    config = system.metadata.observation_config()
    assert np.array_equal(jac.taus[0], [0.0, 0.0])
    assert np.array_equal(jac.taus[1:], _commands(config, jac.actions)[:-1])
    assert np.array_equal(gs.taus, _commands(config, gs.actions))
    # ... which changes the episode (the policy is collision-free in the loop it was trained in)
    assert not np.array_equal(jac.actions, gs.actions)
    assert not gs.collided.any()
    assert np.max(np.abs(jac.states - gs.states)) > 0.1
    assert np.array_equal(jac.states[1], _one_step_without_thrust(system, scenario))


def _commands(config, actions) -> np.ndarray:
    out, tau_u = [], 0.0
    for a in actions:
        tau_u, tau_r, _ = apply_action(config, int(a), tau_u)
        out.append((tau_u, tau_r))
    return np.array(out)


def _one_step_without_thrust(system: ClosedLoopSystem, scenario: Scenario) -> np.ndarray:
    vessel = system.vessel
    vessel.set_parameters({"disturbance_gain": 1.0})
    vessel.reset(dict(zip(("x", "y", "psi"), scenario.start, strict=True)))
    vessel.set_values({"tau_u": 0.0, "tau_r": 0.0})
    vessel.do_step(0.5)
    return np.array([vessel.get_value(n) for n in ("x", "y", "psi", "u", "v", "r")])


# --- SSP: structure, libcosim, fmpy -----------------------------------------------------


@pytest.fixture(scope="module")
def paper_ssp(systems, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("ssp") / "system.ssp"
    return write_ssp(systems["paper"], OFF_ORIGIN, path, disturbance_gain=1.0)


def test_ssp_file_structure(systems, paper_ssp):
    system = systems["paper"]
    with zipfile.ZipFile(paper_ssp) as z:
        names = set(z.namelist())
        ssd = z.read(SSD_NAME)
    assert names == {
        SSD_NAME,
        "resources/Vessel.fmu",
        "resources/Sensors.fmu",
        "resources/Controller.fmu",
    }
    validate_ssd(ssd)  # SSP 1.0 XSD (fmpy's copy); fmpy's reader validates it again:
    from fmpy.ssp.ssd import read_ssd as fmpy_read_ssd

    assert [c.name for c in fmpy_read_ssd(str(paper_ssp)).system.elements] == [
        "Vessel",
        "Sensors",
        "Controller",
    ]
    info = read_ssd(paper_ssp)
    comps = info["components"]
    assert {n: c["source"] for n, c in comps.items()} == {
        n: f"resources/{n}.fmu" for n in ("Vessel", "Sensors", "Controller")
    }
    # FMU-to-FMU connections only, exactly the master's
    assert info["connections"] == [
        (c.start_element, c.start_connector, c.end_element, c.end_connector)
        for c in system.connections
    ]
    assert all(c[0] in comps and c[2] in comps for c in info["connections"])
    assert ("Vessel", "x", "Sensors", "x") in info["connections"]
    assert ("Sensors", "sigma", "Controller", "sigma") in info["connections"]
    assert ("Vessel", "u", "Controller", "u") in info["connections"]
    assert ("Controller", "tau_r", "Vessel", "tau_r") in info["connections"]
    # connector kinds are the FMU causalities
    for name, comp in comps.items():
        variables = system.fmus[name].variables
        for connector, kind in comp["connectors"].items():
            assert variables[connector].causality == kind
    assert comps["Controller"]["connectors"]["tau_u"] == "output"
    assert comps["Sensors"]["connectors"]["x"] == "input"
    # the episode's values
    assert comps["Vessel"]["parameters"] == {
        "disturbance_gain": 1.0,
        "x": 0.5,
        "y": -0.4,
        "psi": 0.3,
    }
    sensors = comps["Sensors"]["parameters"]
    assert (sensors["goal_x"], sensors["goal_y"], sensors["n_obstacles"]) == (10.0, 8.0, 3.0)
    assert sensors["goal_tolerance"] == OFF_ORIGIN.goal_tolerance
    for k, ob in enumerate(OFF_ORIGIN.obstacles):
        assert (
            sensors[f"obstacle_{k}_x"],
            sensors[f"obstacle_{k}_y"],
            sensors[f"obstacle_{k}_r"],
        ) == (ob.x, ob.y, ob.radius)
    assert len([p for p in sensors if p.startswith("obstacle_")]) == 3 * system.max_obstacles
    assert comps["Controller"]["parameters"] == {}
    assert (info["start_time"], info["stop_time"], info["step_size"]) == (0.0, 25.0, 0.5)


def test_an_invalid_ssd_is_refused(paper_ssp):
    with zipfile.ZipFile(paper_ssp) as z:
        ssd = z.read(SSD_NAME)
    with pytest.raises(SSPError, match="SSP 1.0 schema.*kind"):
        validate_ssd(ssd.replace(b'kind="input"', b'kind="sideways"', 1))


def test_libcosim_equals_our_jacobi_master(systems, paper_ssp, tmp_path):
    """libcosim's fixed-step algorithm on the SSP file is our Jacobi order, to the bit: paper
    policy off the origin with disturbance (inline values), relative policy on a random
    layout (.ssv resources)."""
    relative_scenario = random_scenario(np.random.default_rng(3))
    relative_ssp = write_ssp(
        systems["relative"],
        relative_scenario,
        tmp_path / "rel.ssp",
        disturbance_gain=0.5,
        parameter_values="ssv",
    )
    assert "resources/Sensors.ssv" in zipfile.ZipFile(relative_ssp).namelist()
    cases = [
        ("paper", OFF_ORIGIN, 1.0, paper_ssp),
        ("relative", relative_scenario, 0.5, relative_ssp),
    ]
    for mode, scenario, gain, ssp in cases:
        ours = systems[mode].run_episode(scenario, disturbance_gain=gain, order="jacobi")
        theirs = run_ssp_libcosim(ssp)
        assert theirs.order == "libcosim"
        assert np.array_equal(theirs.states[0], [*scenario.start, 0.0, 0.0, 0.0])
        assert np.array_equal(theirs.actions, ours.actions)
        assert np.max(np.abs(theirs.states - ours.states)) <= 1e-9
        _assert_same(theirs, ours)  # in fact bitwise
        gs = systems[mode].run_episode(scenario, disturbance_gain=gain)
        assert not np.array_equal(theirs.actions, gs.actions)


def test_libcosim_equals_our_jacobi_master_with_shorter_steps(systems, tmp_path):
    """h = 0.2 s: the controller holds its commands between its 0.5 s samples. libcosim's
    times are whole nanoseconds, ours sums of h, so they differ in the last bit and so do the
    (time-dependent) disturbed states; within 1e-9 all the same."""
    system = systems["paper"]
    ssp = write_ssp(
        system, OFF_ORIGIN, tmp_path / "fine.ssp", disturbance_gain=1.0, h=0.2, steps=60
    )
    ours = system.run_episode(OFF_ORIGIN, disturbance_gain=1.0, h=0.2, steps=60, order="jacobi")
    theirs = run_ssp_libcosim(ssp)
    assert np.array_equal(theirs.actions, ours.actions)
    assert np.array_equal(theirs.taus, ours.taus)
    assert np.max(np.abs(theirs.states - ours.states)) <= 1e-9
    assert np.array_equal(theirs.collided, ours.collided)


def test_fmpy_ssp_starts_every_connection_at_zero(systems, tmp_path):
    """fmpy.ssp is Jacobi too, but its connections start at 0.0: at t = 0 the Controller sees
    all-zero inputs rather than the start state and its sensors."""
    system = systems["relative"]
    scenario = random_scenario(np.random.default_rng(3))
    ssp = write_ssp(system, scenario, tmp_path / "rel.ssp", disturbance_gain=0.0, steps=10)
    result = run_ssp_fmpy(ssp)
    assert len(result) == 10 and np.array_equal(result["time"], np.arange(10) * 0.5)
    jacobi = system.run_episode(scenario, disturbance_gain=0.0, steps=10, order="jacobi")
    controller = system.controller
    controller.reset()
    controller.do_step(0.5)  # every input at its start value 0.0
    zero_input_action = controller.get_value("action")
    assert result["Controller.action"][0] == zero_input_action != jacobi.actions[0]
    # the vessel's first step (start state from the bindings, no thrust yet) is the same
    state_1 = [result[f"Vessel.{n}"][0] for n in ("x", "y", "psi", "u", "v", "r")]
    assert np.array_equal(state_1, jacobi.states[1])


# --- bad input ----------------------------------------------------------------------------


def test_an_fmu_lacking_a_variable_is_refused(exported, vessel_fmu):
    result = exported["paper"]
    with pytest.raises(
        CosimError,
        match=rf"Sensors FMU {re.escape(str(vessel_fmu))} lacks the input variable"
        r"\(s\) \['x', 'y', 'psi'\]",
    ):
        ClosedLoopSystem(vessel_fmu, vessel_fmu, result.fmus[2], result.metadata)
    # the whole path: the file is named (issue 27 item 9)
    controller = re.escape(str(result.fmus[2]))
    with pytest.raises(CosimError, match=rf"Vessel FMU {controller} lacks the output .*'x'"):
        ClosedLoopSystem(result.fmus[2], vessel_fmu, result.fmus[2], result.metadata)


def test_too_many_obstacles_are_refused(systems, tmp_path):
    system = systems["paper"]
    crowd = Scenario(
        name="crowd",
        start=(0.0, 0.0, 0.0),
        goal=(10.0, 0.0),
        obstacles=tuple(Obstacle(4.0 * k, 20.0) for k in range(17)),
    )
    with pytest.raises(
        CosimError, match="'crowd' has 17 obstacles; the Sensors FMU Sensors.fmu takes at most 16"
    ):
        system.run_episode(crowd, disturbance_gain=0.0)
    with pytest.raises(CosimError, match="has 17 obstacles"):
        write_ssp(system, crowd, tmp_path / "crowd.ssp", disturbance_gain=0.0)
    assert not (tmp_path / "crowd.ssp").exists()
    system.run_episode(paper_scenario(), disturbance_gain=0.0, steps=2)  # still usable


def test_a_controller_that_does_not_fit_is_refused(exported, sensors_fmus, vessel_fmu, tmp_path):
    paper, relative = exported["paper"], exported["relative"]
    # the FMU and the metadata of different policies
    with pytest.raises(
        CosimError,
        match=r"has the inputs \['sigma', 'u'.*lists the sensors "
        r"\['goal_distance'",
    ):
        ClosedLoopSystem(vessel_fmu, sensors_fmus["relative"], paper.fmus[2], relative.metadata)
    # a relative-mode controller on paper-mode sensors
    with pytest.raises(
        CosimError,
        match=r"input\(s\) \['goal_distance', 'goal_bearing', "
        r"'range_0'.*built for relative mode",
    ):
        ClosedLoopSystem(vessel_fmu, sensors_fmus["paper"], relative.fmus[2], relative.metadata)
    # sensors built for another sonar range than the policy's
    config = replace(paper.metadata.observation_config(), sonar_range=2.5)
    short = build_sensors_fmu(tmp_path / "Sensors.fmu", config)
    with pytest.raises(CosimError, match="sonar_range = 2.5 in the Sensors FMU, 3.0 in the"):
        ClosedLoopSystem(vessel_fmu, short, paper.fmus[2], paper.metadata)


def test_bad_episode_arguments_are_refused(systems):
    system = systems["paper"]
    for kwargs, match in (
        ({"order": "sideways"}, "order = 'sideways' must be one of"),
        ({"steps": 0}, "steps = 0 must be a positive integer"),
        ({"h": math.nan}, "h = nan must be positive"),
        ({"start_state": (1.0, 2.0)}, "start_state has 2 values"),
        ({"start_state": {"z": 1.0}}, "unknown keys"),
    ):
        with pytest.raises(CosimError, match=match):
            system.run_episode(paper_scenario(), disturbance_gain=0.0, **kwargs)


def test_the_fmus_are_ours_to_close(exported, sensors_fmus, vessel_fmu):
    result = exported["paper"]
    with ClosedLoopSystem(
        vessel_fmu, sensors_fmus["paper"], result.fmus[2], result.metadata
    ) as system:
        fmus = list(system.fmus.values())
        assert all(isinstance(f, FMU) and not f.closed for f in fmus)
    assert all(f.closed for f in fmus)


def test_fmi3_vessel_runs_in_our_master_but_not_in_libcosim(
    exported, sensors_fmus, vessel_fmu3, systems, tmp_path
):
    result = exported["paper"]
    with ClosedLoopSystem(
        vessel_fmu3, sensors_fmus["paper"], result.fmus[2], result.metadata
    ) as mixed:
        assert mixed.vessel.fmi_version == 3
        trace = mixed.run_episode(paper_scenario(), disturbance_gain=1.0, steps=10)
        ssp = write_ssp(mixed, paper_scenario(), tmp_path / "fmi3.ssp", disturbance_gain=1.0)
    reference = systems["paper"].run_episode(paper_scenario(), disturbance_gain=1.0, steps=10)
    _assert_same(trace, reference)
    with pytest.raises(
        SSPError,
        match=r"Vessel \(resources/Vessel.fmu\) is an FMI 3.0 FMU; "
        "libcosim runs FMI 2.0 only",
    ):
        run_ssp_libcosim(ssp)


def test_cli_export_ssp_runs_in_libcosim_like_our_jacobi_master(exported, vessel_fmu, tmp_path):
    from cdrloa.cli import main as cli_main

    out = tmp_path / "system.ssp"
    args = [
        "export-ssp",
        "--controller-fmu",
        str(exported["paper"].fmus[2]),
        "--fmu",
        str(vessel_fmu),
        "--disturbance",
        "on",
        "--out",
        str(out),
    ]
    assert cli_main([*args, "--check-libcosim"]) == 0
    assert read_ssd(out)  # a readable SSP
    assert cli_main([*args, "--scenario", "random:2"]) == 2  # one scenario only
    assert cli_main([*args, "--steps", "0"]) == 2


LIBCOSIM_LOAD = """
import sys
from libcosimpy.CosimExecution import CosimExecution
from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
from libcosimpy.CosimSlave import CosimLocalSlave

log_output_level(CosimLogLevel.INFO)
execution = CosimExecution.from_step_size(step_size=100_000_000)
for i, path in enumerate(sys.argv[1:]):
    assert execution.add_local_slave(CosimLocalSlave(fmu_path=path, instance_name=f"m{i}")) >= 0
print("loaded", len(sys.argv) - 1)
"""


def test_libcosim_loads_our_fmus_without_error_lines(exported, sensors_fmus, vessel_fmu):
    """libcosim parses model descriptions with the FMI Library, whose older versions call an
    FMI 2 independent variable without a start attribute an error ("Start attribute is
    required"); our FMI 2 descriptions leave the (optional) independent variable out, so the
    log of loading every FMU of the closed loop has no error line."""
    fmus = [vessel_fmu, *sensors_fmus.values(), *(r.fmus[2] for r in exported.values())]
    done = subprocess.run(
        [sys.executable, "-c", LIBCOSIM_LOAD, *map(str, fmus)], capture_output=True, text=True
    )
    log = done.stdout + done.stderr
    assert done.returncode == 0 and f"loaded {len(fmus)}" in log, log
    errors = [line for line in log.splitlines() if "[error]" in line or "[warning]" in line]
    assert not errors, "\n".join(errors)
