"""cdrloa.plant: reproducible resets, independent instances, agreement with fmpy's own API,
and no memory growth over many reset and instantiate/free cycles."""

from __future__ import annotations

import gc

import numpy as np
import psutil
import pytest
from fmi_raw import RawFmu
from fmpy import simulate_fmu

from cdrloa.fmi.fmu import FMU, FMUDiverged, FMUError, FMUInputError
from cdrloa.plant import OUTPUTS, Plant, PlantDiverged, PlantError, PlantInputError

rng = np.random.default_rng(7)
THRUSTS = rng.uniform([-5, -5], [25, 5], size=(200, 2))


def trajectory(plant: Plant, thrusts=THRUSTS, **reset) -> np.ndarray:
    plant.reset(**reset)
    return np.array([plant.step(*t).copy() for t in thrusts])


def test_reset_reproduces_a_trajectory_bit_for_bit(any_fmu):
    with Plant(any_fmu, step_size=0.25) as plant:
        first = trajectory(plant, initial_state={"x": 1.0, "psi": 0.3})
        trajectory(plant, THRUSTS[::-1], parameters={"disturbance_gain": 0.5})  # disturb it
        plant.set_parameters({"disturbance_gain": 1.0})
        again = trajectory(plant, initial_state={"x": 1.0, "psi": 0.3})
    assert np.abs(first[-1]).max() > 1.0
    np.testing.assert_array_equal(again, first)


def test_initial_state_and_parameters_take_effect(any_fmu):
    with Plant(any_fmu, parameters={"disturbance_gain": 0.0}) as plant:
        state = plant.reset(initial_state=[1.0, 2.0, 0.5, 0.2, 0.0, 0.0])
        np.testing.assert_array_equal(state, [1.0, 2.0, 0.5, 0.2, 0.0, 0.0])
        assert plant.get("disturbance_gain") == 0.0 and plant.time == 0.0
        calm = trajectory(plant)
        windy = trajectory(plant, parameters={"disturbance_gain": 1.0})
        assert plant.get("disturbance_gain") == 1.0
    assert np.abs(calm - windy).max() > 0.1


def test_eight_instances_stay_independent(any_fmu):
    inputs = [THRUSTS * (1 + 0.1 * k) for k in range(8)]
    plants = [Plant(any_fmu, instance_name=f"v{k}") for k in range(8)]
    try:
        for p in plants:
            p.reset()
        together = np.zeros((8, len(THRUSTS), 6))
        for i in range(len(THRUSTS)):  # interleaved stepping
            for k, p in enumerate(plants):
                together[k, i] = p.step(*inputs[k][i])
        alone = [trajectory(p, inputs[k]) for k, p in enumerate(plants)]
    finally:
        for p in plants:
            p.close()
    for k in range(8):
        np.testing.assert_array_equal(together[k], alone[k])
    assert len({together[k, -1, 0] for k in range(8)}) == 8


def test_hot_path_matches_fmpy_simulate(any_fmu):
    start = {"tau_u": 10.0, "tau_r": -2.0, "x": 0.5}
    ref = simulate_fmu(str(any_fmu), stop_time=10.0, output_interval=0.1, start_values=start)
    with Plant(any_fmu, step_size=0.1) as plant:
        plant.reset(initial_state={"x": 0.5})
        ours = np.array([plant.step(10.0, -2.0).copy() for _ in range(100)])
    expected = np.column_stack([ref[n][1:] for n in OUTPUTS])
    np.testing.assert_allclose(ours, expected, rtol=0, atol=1e-12)


def test_state_view_is_read_only(any_fmu):
    with Plant(any_fmu) as plant:
        state = plant.step(1.0, 0.0)
        with pytest.raises(ValueError):
            state[0] = 1.0


def test_missing_fmu_file_names_the_fix(tmp_path):
    with pytest.raises(FileNotFoundError, match="cdrloa build-fmu"):
        Plant(tmp_path / "nope.fmu")


def rss_growth(action, warmup: int, cycles: int) -> int:
    process = psutil.Process()
    for _ in range(warmup):  # also lets malloc reuse what start-up freed
        action()
    gc.collect()
    before = process.memory_info().rss
    for _ in range(cycles):
        action()
    gc.collect()
    return process.memory_info().rss - before


def test_thirty_thousand_resets_do_not_grow_memory(any_fmu):
    with Plant(any_fmu) as plant:

        def episode():
            plant.reset()
            plant.step(5.0, 1.0)

        # a leak of 20 bytes per reset would add 600 KB; a one-off allocation elsewhere in the
        # process once added 300 KB in CI, hence the long run and the 512 KB margin
        growth = rss_growth(episode, warmup=2_000, cycles=30_000)
    assert growth < 512 * 1024, f"RSS grew by {growth} bytes over 30,000 resets"


def test_instantiate_free_cycles_do_not_grow_memory(any_fmu):
    fmu = RawFmu(any_fmu)
    try:

        def cycle():
            assert fmu.instantiate()
            fmu.free_instance()

        # one leaked instance is > 600 bytes, so 5,000 cycles would leak > 3 MB
        growth = rss_growth(cycle, warmup=200, cycles=5_000)
    finally:
        fmu.close()
    assert growth < 512 * 1024, f"RSS grew by {growth} bytes over 5,000 instantiate/free cycles"


def test_each_plant_gets_its_own_fmu_messages(any_fmu):
    a, b = Plant(any_fmu, instance_name="a"), Plant(any_fmu, instance_name="b")
    try:
        with pytest.raises(PlantInputError, match="tau_u = nan"):
            a.step(float("nan"), 0.0)
        with pytest.raises(PlantInputError, match="tau_r = 2000") as info:
            b.step(0.0, 2000.0)
        assert "nan" not in str(info.value)  # nothing of a's leaked into b's error
        b.close()
        del b
        gc.collect()
        with pytest.raises(PlantInputError, match="tau_u = inf"):  # b's callback is gone
            a.step(float("inf"), 0.0)
    finally:
        a.close()


def test_closed_plant_refuses_to_step(any_fmu):
    plant = Plant(any_fmu)
    plant.close()
    with pytest.raises(PlantError, match="closed"):
        plant.step(1.0, 0.0)
    with pytest.raises(PlantError, match="closed"):
        plant.reset()


def test_rejected_parameters_are_not_kept(any_fmu):
    with Plant(any_fmu) as plant:
        with pytest.raises(PlantInputError, match=r"m = -5 is out of range \[0.001, 1e\+06\]"):
            plant.set_parameters({"m": -5.0})
        with pytest.raises(PlantInputError, match="Iz = nan is not a finite number"):
            plant.reset(parameters={"Iz": float("nan")})
        with pytest.raises(PlantError, match="m11"):
            plant.reset(parameters={"X_udot": 30.0})  # in range, but M is not positive definite
        assert plant.parameters == {}
        plant.reset()  # the last good parameters still work
        plant.step(1.0, 0.0)


def test_plant_errors_are_the_generic_fmu_errors(any_fmu):
    assert (PlantError, PlantInputError, PlantDiverged) == (FMUError, FMUInputError, FMUDiverged)
    with Plant(any_fmu) as plant:
        assert isinstance(plant.fmu, FMU) and plant.fmu.instance_name == "vessel"
        with pytest.raises(PlantInputError, match="both must be numbers"):
            plant.step("full", 0.0)
        with pytest.raises(PlantInputError, match="step_size = -1"):
            plant.step_size = -1.0
        assert plant.step_size == 0.1
        port = plant.fmu.port(["disturbance_gain"])
        try:
            plant.fmu.set(port)  # a parameter in step mode: rejected by the generic layer's FMU
        except PlantError as error:
            assert "cannot be set" in str(error) and error.instance_name == "vessel"
        else:
            pytest.fail("setting a parameter in step mode was accepted")
        plant.step(1.0, 0.0)


def test_a_failed_reset_also_drops_parameters_set_since_the_last_good_one(any_fmu):
    with Plant(any_fmu, parameters={"disturbance_gain": 0.5}) as plant:
        plant.set_parameters({"X_udot": 30.0})
        with pytest.raises(PlantError, match="m11"):
            plant.reset()
        assert plant.parameters == {"disturbance_gain": 0.5}
        plant.reset()
        plant.step(1.0, 0.0)
