"""The FMU's error contract, checked through raw FMI calls and through cdrloa.plant.

Bad input -> Error with a log message naming what is wrong, the call changes nothing and the
process keeps running; numerical blow-up inside a step -> Discard with terminated status."""

from __future__ import annotations

import ctypes
import math
import subprocess
import sys

import numpy as np
import pytest
from fmi_raw import DISCARD, ERROR, OK, RawFmu

from cdrloa.fmi.builder import DEFAULT_SOURCE_DIR, find_compiler
from cdrloa.fmi.fmu import FMU, FMUInputError
from cdrloa.plant import Plant, PlantDiverged, PlantError, PlantInputError

# negative cubic damping and full thrust: the surge speed grows without bound
BLOW_UP = {"X_uuu": 100.0, "X_absu_u": 0.0}


@pytest.fixture
def raw(any_fmu):
    fmu = RawFmu(any_fmu)
    assert fmu.instantiate()
    yield fmu
    fmu.free_instance()
    fmu.close()


def initialized(fmu: RawFmu, **values) -> RawFmu:
    if values:
        assert fmu.set(values) == OK
    assert fmu.enter_init() == OK
    assert fmu.exit_init() == OK
    return fmu


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("name", ["tau_u", "tau_r", "m", "x"])
def test_non_finite_values_are_rejected_and_change_nothing(raw, name, bad):
    assert raw.set({name: bad}) == ERROR
    assert name in raw.last_message() and "not a finite number" in raw.last_message()
    initialized(raw)
    status, (value,) = raw.get([name])
    assert status == OK and math.isfinite(value)
    assert raw.do_step(0.0, 0.1) == OK  # the instance is still usable


def test_non_finite_input_in_step_mode_keeps_the_instance_running(raw):
    initialized(raw)
    assert raw.set({"tau_u": 3.0}) == OK
    assert raw.set({"tau_u": math.nan}) == ERROR
    assert raw.get(["tau_u"]) == (OK, [3.0])
    assert raw.do_step(0.0, 0.1) == OK


def test_unknown_value_reference(raw):
    assert raw.set([(999, 1.0)]) == ERROR
    assert "unknown value reference 999" in raw.last_message()
    initialized(raw)
    assert raw.get([999])[0] == ERROR
    assert "unknown value reference 999" in raw.last_message()


def test_a_rejected_multi_value_call_sets_nothing(raw):
    vr = raw.vr
    assert raw.set([(vr["tau_u"], 7.0), (vr["tau_r"], math.nan)]) == ERROR
    initialized(raw)
    assert raw.get(["tau_u", "tau_r"]) == (OK, [0.0, 0.0])


@pytest.mark.parametrize("h", [0.0, -0.1, math.nan, math.inf])
def test_non_positive_or_non_finite_step(raw, h):
    initialized(raw)
    assert raw.do_step(0.0, h) == ERROR
    assert "communicationStepSize" in raw.last_message()
    assert raw.do_step(0.0, 0.1) == OK


def test_a_step_needing_too_many_sub_steps_is_rejected(raw):
    initialized(raw)
    assert raw.do_step(0.0, 1e300) == ERROR  # would overflow the sub-step count
    assert "needs more than 1e+07 RK4 sub-steps" in raw.last_message()
    assert raw.do_step(0.0, 0.1) == OK  # time did not move


def test_communication_point_must_match_the_fmu_time(raw):
    initialized(raw)
    assert raw.do_step(0.5, 0.1) == ERROR
    assert "does not match" in raw.last_message()


def test_wrong_call_sequence(raw):
    assert raw.do_step(0.0, 0.1) == ERROR
    assert "must not be called in state Instantiated" in raw.last_message()
    assert raw.exit_init() == ERROR
    assert raw.get(["x"])[0] == ERROR
    assert raw.terminate() == ERROR
    initialized(raw)
    assert raw.enter_init() == ERROR
    assert raw.set({"m": 30.0}) == ERROR  # parameters are fixed after initialisation
    assert "cannot be set in state StepMode" in raw.last_message()
    assert raw.set({"x": 1.0}) == ERROR  # so is the initial state
    assert raw.set([(0, 1.0)]) == ERROR  # time is never settable
    assert raw.terminate() == OK
    assert raw.do_step(0.0, 0.1) == ERROR
    assert raw.reset() == OK
    initialized(raw)
    assert raw.do_step(0.0, 0.1) == OK


def test_calls_of_every_variable_type_share_one_state_table(raw):
    getter = "fmi2GetInteger" if raw.version == 2 else "fmi3GetInt32"
    assert raw.get_no_integers() == ERROR  # getters need InitializationMode or later
    assert raw.last_message() == f"{getter} must not be called in state Instantiated"
    initialized(raw)
    assert raw.get_no_integers() == OK
    assert raw.terminate() == OK
    assert raw.get_no_integers() == OK


def test_debug_logging_categories(raw):
    categories = ["logStatusWarning", "logStatusDiscard", "logStatusError", "logStatusFatal"]
    assert raw.set_debug_logging(True, [*categories, "logAll"]) == OK
    assert raw.set_debug_logging(True, ["logAll", "logNope"]) == ERROR
    assert raw.last_message().endswith("SetDebugLogging: unknown log category 'logNope'")
    initialized(raw)
    assert raw.terminate() == OK
    assert raw.set_debug_logging(False, []) == OK  # allowed in every state


def test_fmi2_status_queries_need_a_step_mode(vessel_fmu):
    fmu = RawFmu(vessel_fmu)
    try:
        assert fmu.instantiate()
        value = ctypes.c_int()
        query = fmu.f["fmi2GetBooleanStatus"]
        assert query(fmu.c, 3, ctypes.byref(value)) == ERROR
        assert "fmi2GetBooleanStatus must not be called in state Instantiated" in fmu.last_message()
        initialized(fmu)
        assert query(fmu.c, 3, None) == ERROR
        assert fmu.last_message() == "fmi2GetBooleanStatus: value is NULL"
        assert query(fmu.c, 3, ctypes.byref(value)) == OK and value.value == 0
        fmu.free_instance()
    finally:
        fmu.close()


@pytest.mark.parametrize(
    "name, value", [("m", -23.8), ("Iz", 0.0), ("integrator_step", 0.0), ("tau_u", 1e4)]
)
def test_out_of_range_values(raw, name, value):
    assert raw.set({name: value}) == ERROR
    assert f"{name} = {value:g} is out of range" in raw.last_message()


def test_mass_matrix_must_be_positive_definite(raw):
    assert raw.set({"X_udot": 30.0}) == OK  # in range, but m - X_udot < 0
    assert raw.enter_init() == OK
    assert raw.exit_init() == ERROR
    assert "m11" in raw.last_message()


def test_wrong_instantiation_token(any_fmu):
    fmu = RawFmu(any_fmu)
    try:
        assert not fmu.instantiate(token="{not-the-token}")
        assert "does not match" in fmu.last_message()
        assert fmu.instantiate()  # the library is still usable
        fmu.free_instance()
    finally:
        fmu.close()


def test_blow_up_is_discard_with_terminated_status(raw):
    initialized(raw, **BLOW_UP)
    assert raw.set({"tau_u": 1000.0}) == OK
    status, t = OK, 0.0
    while status == OK and t < 10.0:
        status = raw.do_step(t, 0.1)
        t += 0.1
    assert status == DISCARD
    assert "diverged" in raw.last_message()
    assert raw.terminated()
    status, state = raw.get(["x", "y", "psi", "u", "v", "r"])
    assert status == OK and all(math.isfinite(s) for s in state)  # last good state kept
    assert raw.do_step(t, 0.1) == ERROR  # no stepping past a divergence
    assert raw.terminate() == OK
    assert raw.reset() == OK
    initialized(raw)
    assert raw.do_step(0.0, 0.1) == OK


def test_plant_exceptions_name_variable_and_value(any_fmu):
    with Plant(any_fmu) as plant:
        with pytest.raises(PlantInputError, match="tau_u = nan is not a finite number"):
            plant.step(math.nan, 0.0)
        with pytest.raises(PlantInputError, match=r"tau_r = 5000 is out of range"):
            plant.step(0.0, 5000.0)
        with pytest.raises(PlantInputError, match="communicationStepSize = -1"):
            plant.step(1.0, 0.0, dt=-1.0)
        plant.step(1.0, 0.0)  # still running after rejected calls
        with pytest.raises(PlantInputError, match=r"m = -1 is out of range"):
            plant.reset(parameters={"m": -1.0})
        assert "m" not in plant.parameters  # a rejected reset leaves the parameters as they were
        with pytest.raises(PlantInputError, match="not FMU parameters"):
            plant.reset(parameters={"mass": 1.0})
        with pytest.raises(PlantInputError, match="unknown keys"):
            plant.reset(initial_state={"z": 1.0})
        with pytest.raises(PlantError, match="m11"):
            plant.reset(parameters={"X_udot": 30.0})
        state = plant.reset()
        assert np.all(state == 0.0)


def test_plant_divergence_raises_and_reset_recovers(any_fmu):
    with Plant(any_fmu, parameters=BLOW_UP) as plant:
        with pytest.raises(PlantDiverged, match="diverged") as info:
            for _ in range(100):
                plant.step(1000.0, 0.0)
        assert 0.0 < info.value.time < 10.0
        assert plant.time == pytest.approx(info.value.time)
        assert np.all(np.isfinite(plant.state))
        with pytest.raises(PlantError, match="reset"):
            plant.step(1.0, 0.0)
        plant.reset(parameters={"X_uuu": -5.8664})
        plant.step(1.0, 0.0)


NON_FINITE = [math.nan, math.inf, -math.inf]
BAD_EXPERIMENTS = [  # argument, its value, what the message says of it
    *(("startTime", bad, "is not finite") for bad in NON_FINITE),
    *(("tolerance", bad, "is not finite") for bad in NON_FINITE),
    ("tolerance", -1e-4, "must not be negative"),
    *(("stopTime", bad, "is not finite") for bad in NON_FINITE),
    ("stopTime", 1.0, "is before startTime = 2"),
]
_KEYWORD = {"startTime": "start_time", "tolerance": "tolerance", "stopTime": "stop_time"}


def experiment_call(fmu: RawFmu, argument: str, value: float) -> int:
    """fmi2SetupExperiment alone (FMI 2) or fmi3EnterInitializationMode (FMI 3) with one bad
    argument, the others valid (startTime 2, tolerance 1e-6, stopTime 3)."""
    kwargs = {"start_time": 2.0, "tolerance": 1e-6, "stop_time": 3.0, _KEYWORD[argument]: value}
    return fmu.setup_experiment(**kwargs) if fmu.version == 2 else fmu.enter_init(**kwargs)


@pytest.mark.parametrize("argument, value, says", BAD_EXPERIMENTS)
def test_unusable_experiment_arguments_are_rejected(raw, argument, value, says):
    """fmi2SetupExperiment / fmi3EnterInitializationMode: Error naming the argument and its
    value; the instance stays in Instantiated."""
    assert experiment_call(raw, argument, value) == ERROR
    assert f"{argument} = {value:g} {says}" in raw.last_message(), raw.last_message()
    assert raw.exit_init() == ERROR  # still Instantiated
    assert raw.enter_init(start_time=2.0, tolerance=1e-6, stop_time=3.0) == OK
    assert raw.exit_init() == OK
    assert raw.get(["time"]) == (OK, [2.0])
    assert raw.do_step(2.0, 0.1) == OK


@pytest.mark.parametrize("argument, value, says", BAD_EXPERIMENTS)
def test_a_rejected_fmi2_setup_experiment_keeps_the_earlier_one(vessel_fmu, argument, value, says):
    fmu = RawFmu(vessel_fmu)
    try:
        assert fmu.instantiate()
        assert fmu.setup_experiment(start_time=5.0) == OK
        assert experiment_call(fmu, argument, value) == ERROR
        assert f"{argument} = {value:g} {says}" in fmu.last_message()
        assert fmu.f["fmi2EnterInitializationMode"](fmu.c) == OK  # with startTime = 5
        assert fmu.exit_init() == OK
        assert fmu.get(["time"]) == (OK, [5.0])
        fmu.free_instance()
    finally:
        fmu.close()


STATE = ["x", "y", "psi", "u", "v", "r"]


@pytest.mark.parametrize("t0, h", [(1e300, 0.5), (2.0**53, 0.5), (1.65e308, 0.1)])
def test_a_step_below_the_time_resolution_is_rejected(raw, t0, h):
    """t + h == t in floating point: the time would stand still (and near 1.6e308 the
    disturbance's argument 1.1 t overflows, which used to be reported as a divergence)."""
    assert raw.set({"tau_u": 5.0}) == OK
    assert raw.enter_init(start_time=t0) == OK and raw.exit_init() == OK
    before = raw.get(STATE)
    assert raw.do_step(t0, h) == ERROR
    message = raw.last_message()
    assert f"the step is below the time resolution at t = {t0:.17g}" in message, message
    assert f"currentCommunicationPoint = {t0:.17g}" in message
    assert f"communicationStepSize = {h:g}" in message
    assert raw.get(["time"]) == (OK, [t0])  # nothing changed
    assert raw.get(STATE) == before
    assert not raw.terminated()  # not a divergence: the instance is still usable
    assert raw.set({"tau_u": 1.0}) == OK
    if t0 == 2.0**53:  # here a step of 4 s is representable
        assert raw.do_step(t0, 4.0) == OK
        assert raw.get(["time"]) == (OK, [t0 + 4.0])
    assert raw.terminate() == OK
    assert raw.reset() == OK


def test_the_wrapper_reports_a_step_below_the_time_resolution_as_an_input_error(any_fmu):
    with FMU(any_fmu) as fmu:
        fmu.reset(start_time=1e300)
        with pytest.raises(FMUInputError, match="below the time resolution at t = 1.0000"):
            fmu.do_step(0.5)
        assert fmu.time == 1e300
        fmu.reset()  # the instance is fine
        fmu.do_step(0.5)
        assert fmu.time == 0.5


def test_a_step_whose_end_time_overflows_is_rejected(raw):
    t0 = 1.7e308
    assert raw.enter_init(start_time=t0) == OK and raw.exit_init() == OK
    assert raw.do_step(t0, 1e308) == ERROR
    message = raw.last_message()
    assert (
        f"currentCommunicationPoint + communicationStepSize = {t0:.17g} + 1e+308 is not finite"
        in message
    ), message
    assert raw.get(["time"]) == (OK, [t0])
    assert raw.terminate() == OK


# One MODEL.do_step of the vessel straight through the model interface, with no glue in front:
# `driver T H GAIN` prints "rc t_reached changed" and the message.
MODEL_DRIVER_C = r"""
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "model_interface.h"

int main(int argc, char **argv) {
    if (argc != 4) return 2;
    const double t = strtod(argv[1], NULL), h = strtod(argv[2], NULL);
    double *values = calloc(MODEL.n_variables, sizeof(double));
    double *before = calloc(MODEL.n_variables, sizeof(double));
    void *data = calloc(1, MODEL.data_size);
    char msg[512] = "";
    for (size_t i = 0; i < MODEL.n_variables; i++) {
        values[i] = MODEL.variables[i].start;
        if (strcmp(MODEL.variables[i].name, "disturbance_gain") == 0) {
            values[i] = strtod(argv[3], NULL);
        }
        if (strcmp(MODEL.variables[i].name, "tau_u") == 0) values[i] = 5.0;
    }
    if (MODEL.initialize(data, values, msg, sizeof msg) != 0) return 3;
    memcpy(before, values, MODEL.n_variables * sizeof(double));
    double reached = -1.0;
    const int rc = MODEL.do_step(data, values, t, h, &reached, msg, sizeof msg);
    const int changed = memcmp(before, values, MODEL.n_variables * sizeof(double)) != 0;
    printf("%d %.17g %d\n%s\n", rc, reached, changed, msg);
    return 0;
}
"""


@pytest.fixture(scope="module")
def model_driver(tmp_path_factory):
    out = tmp_path_factory.mktemp("driver")
    (out / "driver.c").write_text(MODEL_DRIVER_C)
    src = DEFAULT_SOURCE_DIR
    exe = out / "driver"
    subprocess.run(
        [
            find_compiler(),
            "-std=c99",
            "-O2",
            "-Wall",
            f"-I{src / 'glue'}",
            f"-I{src / 'vessel'}",
            str(out / "driver.c"),
            str(src / "vessel" / "vessel.c"),
            str(src / "vessel" / "vessel_binding.c"),
            "-o",
            str(exe),
            "-lm",
        ],
        check=True,
    )

    def run(t: float, h: float, gain: float) -> tuple[int, float, bool, str]:
        out = subprocess.run(
            [str(exe), repr(t), repr(h), repr(gain)], capture_output=True, text=True, check=True
        ).stdout
        head, message = out.split("\n", 1)
        rc, reached, changed = head.split()
        return int(rc), float(reached), changed == "1", message.strip()

    return run


def test_the_model_rejects_a_step_where_the_disturbance_is_not_finite(model_driver):
    """Beyond |t| = DBL_MAX / 1.1 the disturbance's sin(1.1 t) is NaN. The glue never lets
    a step get there (see the time-resolution test); the model, reached directly, says so
    itself instead of reporting a divergence, and changes nothing."""
    t = 1.65e308
    rc, reached, changed, message = model_driver(t, 1.0, 1.0)
    assert rc == 1, message  # 1: the step cannot be taken (the glue's Error)
    assert "the disturbance tau_w of eq. (11) is not finite" in message
    limit = sys.float_info.max / 1.1
    assert f"t = {t:.17g} s" in message and f"1.1 t overflows for |t| > {limit:.6g} s" in message
    assert "diverged" not in message
    assert (reached, changed) == (t, False)
    # just below the limit, and without the disturbance anywhere, the step is taken
    assert model_driver(1.6e308, 1.0, 1.0)[0] == 0
    assert model_driver(t, 1.0, 0.0)[0] == 0
    assert model_driver(-t, 1.0, 1.0)[0] == 1
