"""Controller.fmu (FMI 2.0 and 3.0): the exported policy as a co-simulation FMU, driven through
the generic FMU wrapper, against the closed-loop episodes of the environment + onnxruntime."""

from __future__ import annotations

import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from fmpy.validation import validate_fmu
from fmu_rebuild import rebuild_from_sources

import cdrloa  # noqa: F401  (registers the environment)
from cdrloa.env.observation import measure
from cdrloa.export import export
from cdrloa.export.recording import record_episodes
from cdrloa.fmi.fmu import FMU, FMUError, FMUInputError
from cdrloa.plant import Plant
from cdrloa.policy.onnx_policy import OnnxPolicy

RUNS_DIR = Path(__file__).resolve().parent / "data" / "runs"  # tests/data/make_fixtures.py
RUNS = {"paper": RUNS_DIR / "paper", "relative": RUNS_DIR / "relative"}
OUTPUTS = ("action", "tau_u", "tau_r", "q_0", "q_1", "q_2", "q_3")


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> dict:
    return {
        mode: export(run, tmp_path_factory.mktemp(f"ctrl-{mode}")) for mode, run in RUNS.items()
    }


def _recording(result, vessel_fmu, mode, disturbance, seeds):
    env = gym.make(
        "cdrloa/VesselAvoid-v0",
        scenario="random" if mode == "relative" else "paper",
        obs_mode=mode,
        disturbance=disturbance,
        reward="basic",
        fmu_path=str(vessel_fmu),
    )
    recording = record_episodes(env, OnnxPolicy(result.onnx_path), seeds)
    env.close()
    return recording


def _replay(controller: FMU, sensors: np.ndarray, h: float = 0.5) -> np.ndarray:
    """Feeds recorded sensors at each sample instant; returns the outputs after each doStep."""
    names = [n for n, v in controller.variables.items() if v.causality == "input"]
    inputs = controller.port(names)
    outputs = controller.port(OUTPUTS)
    controller.reset()
    rows = []
    for s in sensors:
        inputs.values[:] = s
        controller.set(inputs)
        controller.do_step(h)
        rows.append(controller.get(outputs).copy())
    return np.array(rows)


def _controller(result, version: int) -> FMU:
    fmu = FMU(result.fmus[version], instance_name=f"controller{version}")
    inputs = [n for n, v in fmu.variables.items() if v.causality == "input"]
    assert inputs == list(result.metadata.sensors)  # the FMU's inputs are the metadata's sensors
    return fmu


@pytest.mark.parametrize("version", [2, 3])
@pytest.mark.parametrize("mode", sorted(RUNS))
def test_controller_fmu_is_valid(exported, mode, version):
    path = exported[mode].fmus[version]
    assert validate_fmu(str(path)) == []
    with zipfile.ZipFile(path) as z:
        names = z.namelist()
    network = exported[mode].c.network_symbol
    for shipped in ("controller_binding.c", f"{network}.c", "cdrloa_policy.c", "glue.c"):
        assert f"sources/{shipped}" in names


@pytest.mark.parametrize("version", [2, 3])
@pytest.mark.parametrize(
    ("mode", "disturbance"), [("paper", False), ("paper", True), ("relative", False)]
)
def test_controller_fmu_takes_the_episodes_actions(
    exported, vessel_fmu, mode, disturbance, version
):
    result = exported[mode]
    seeds = range(1) if mode == "paper" else range(8)  # the paper scenario has one layout
    recording = _recording(result, vessel_fmu, mode, disturbance, seeds)
    with _controller(result, version) as controller:
        for sensors, actions, taus, obs in zip(
            recording.sensors,
            recording.actions,
            recording.taus,
            recording.observations,
            strict=True,
        ):
            out = _replay(controller, sensors)
            assert np.array_equal(out[:, 0].astype(int), actions)
            assert np.array_equal(out[:, 1:3], taus)
            q_ort = OnnxPolicy(result.onnx_path).q_values(obs)
            assert np.max(np.abs(out[:, 3:] - q_ort) / np.maximum(1, np.abs(q_ort))) <= 1e-5


def test_controller_and_vessel_fmus_close_the_loop_like_the_env(exported, vessel_fmu):
    """Gauss–Seidel at each communication point (plant state -> sensors -> controller ->
    plant doStep) with two FMUs reproduces the env's trajectory exactly."""
    result = exported["paper"]
    env = gym.make(
        "cdrloa/VesselAvoid-v0",
        scenario="paper",
        disturbance=True,
        reward="basic",
        fmu_path=str(vessel_fmu),
    )
    policy = OnnxPolicy(result.onnx_path)
    obs, _ = env.reset(seed=0)
    done = False
    while not done:
        obs, _, terminated, truncated, _ = env.step(policy(obs))
        done = terminated or truncated
    inner = env.unwrapped
    scenario, config = inner.scenario, inner.observation_config
    expected = inner.trajectory.copy()
    env.close()

    controller = _controller(result, 2)
    sensors_in = controller.port(result.metadata.sensors)
    commands = controller.port(("tau_u", "tau_r"))
    controller.reset()
    x, y, psi = scenario.start
    with Plant(vessel_fmu, step_size=0.5, parameters={"disturbance_gain": 1.0}) as plant:
        state = plant.reset(initial_state={"x": x, "y": y, "psi": psi})
        trajectory = [tuple(state[:3])]
        for _ in range(50):
            m = measure(
                config, state, scenario.obstacle_array(), scenario.goal, scenario.goal_tolerance
            )
            sensors_in.values[:] = m.sensors
            controller.set(sensors_in)
            controller.do_step(0.5)
            tau_u, tau_r = controller.get(commands)
            state = plant.step(tau_u, tau_r)
            trajectory.append(tuple(state[:3]))
    controller.close()
    assert np.array_equal(np.array(trajectory), expected)


def test_shorter_steps_hold_the_commands_between_samples(exported, vessel_fmu):
    result = exported["paper"]
    sensors = _recording(result, vessel_fmu, "paper", False, range(1)).sensors[0][:10]
    with _controller(result, 2) as controller:
        full = _replay(controller, sensors)
        halves = _replay(controller, np.repeat(sensors, 2, axis=0), h=0.25)
    # the policy samples at t = 0, 0.5, ...: the inputs set at the half steps are not read
    assert np.array_equal(halves[0::2], full) and np.array_equal(halves[1::2], full)


def test_a_step_longer_than_the_sample_period_is_an_error(exported):
    with _controller(exported["paper"], 2) as controller:
        controller.reset()
        with pytest.raises(FMUError, match="exceeds the sample period 0.5 s"):
            controller.do_step(1.0)
        controller.do_step(0.5)  # still usable


@pytest.mark.parametrize("version", [2, 3])
def test_nan_input_is_an_error_and_the_instance_stays_usable(exported, vessel_fmu, version):
    result = exported["paper"]
    sensors = _recording(result, vessel_fmu, "paper", False, range(1)).sensors[0]
    with _controller(result, version) as controller:
        reference = _replay(controller, sensors[:5])
        controller.reset()
        with pytest.raises(FMUInputError, match="x = nan is not a finite number"):
            controller.set_values({"x": float("nan")})
        assert np.array_equal(_replay(controller, sensors[:5]), reference)
        with pytest.raises(FMUError, match="tau_u"):
            controller.set_values({"tau_u": 1.0})  # a calculated output


def test_controller_fmu_rebuilds_from_its_own_sources(exported, vessel_fmu, tmp_path):
    result = exported["paper"]
    sensors = _recording(result, vessel_fmu, "paper", True, range(1)).sensors[0]
    with _controller(result, 2) as controller:
        reference = _replay(controller, sensors)
    rebuilt = rebuild_from_sources(result.fmus[2], tmp_path)
    with FMU(rebuilt, instance_name="rebuilt") as controller:
        assert np.array_equal(_replay(controller, sensors), reference)


@pytest.mark.parametrize("version", [2, 3])
def test_a_step_that_does_not_divide_the_sample_period_warns_once(exported, version, caplog):
    """Issue 26 item 4: at 0.3 s the policy samples late (0.6, 1.2, 1.5 ... s); the FMU says
    so once per instance, as a Warning, and the steps still succeed. 0.25 s says nothing."""
    import logging

    with caplog.at_level(logging.WARNING, logger="cdrloa.fmu"):
        with _controller(exported["paper"], version) as controller:
            controller.reset()
            for _ in range(6):
                controller.do_step(0.3)
            controller.reset()
            controller.do_step(0.3)
        late = [r for r in caplog.records if "does not divide the sample period" in r.getMessage()]
        assert len(late) == 1, [r.getMessage() for r in caplog.records]
        assert "0.3" in late[0].getMessage() and "0.25" in late[0].getMessage()
        caplog.clear()
        with _controller(exported["paper"], version) as controller:
            controller.reset()
            for _ in range(4):
                controller.do_step(0.25)
        assert not [r for r in caplog.records if "sample period" in r.getMessage()]
