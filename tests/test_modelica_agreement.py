"""The Modelica vessel and the C plant FMU implement the same equations (paper eqs. 1-11).

The Modelica source is first checked on its own against an independent numpy RK4 written here
from the paper's equations; the C FMU (FMI 2 and FMI 3) is then checked against Modelica.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
from modelica_reference import STATES, compiled_model, sim_config, simulate_modelica

T_END = 20.0
STEP = 0.1  # FMU communication step
TIMES = np.arange(round(T_END / STEP) + 1) * STEP
FMU_TOL = 1e-4
# rumoca vs the 1e-3 s RK4 measures < 1e-9; 1e-7 leaves room for solver noise while any
# equation or parameter slip shows up orders of magnitude above it.
REF_TOL = 1e-7

THRUSTS = [(10.0, 0.0), (20.0, 5.0), (5.0, -3.0)]
GAINS = [0.0, 1.0]
INITIAL = (1.0, -2.0, 0.5, 0.8, 0.1, -0.2)  # x, y, psi, u, v, r
ZERO = (0.0,) * 6
FMU_FIXTURES = ["vessel_fmu", "vessel_fmu3"]  # FMI 2 and FMI 3 builds, from tests/conftest.py

# Parameter Set B (CDRLOA.Vessel defaults) and the Set A damping of Skjetne et al. (2004),
# typed in again here so that the test does not trust the .mo files.
SET_B = {
    "m": 23.8,
    "Iz": 1.76,
    "xg": 0.046,
    "X_udot": -2.0,
    "Y_vdot": -10.0,
    "Y_rdot": 0.0,
    "N_vdot": 0.0,
    "N_rdot": -1.0,
    "X_u": -0.7225,
    "X_absu_u": -1.3274,
    "X_uuu": -5.8664,
    "Y_v": -0.8612,
    "Y_absv_v": -36.2823,
    "Y_absr_v": -0.805,
    "Y_r": 0.1079,
    "Y_absv_r": -0.845,
    "Y_absr_r": -3.45,
    "N_v": 0.1052,
    "N_absv_v": 5.0437,
    "N_absr_v": 0.13,
    "N_r": -1.9,
    "N_absv_r": 0.08,
    "N_absr_r": -0.75,
}
SET_A_DAMPING = {
    "X_u": -0.72253,
    "X_absu_u": -1.32742,
    "X_uuu": -5.86643,
    "Y_v": -0.88965,
    "Y_absv_v": -36.47287,
    "Y_absr_v": -0.805,
    "Y_r": -7.250,
    "Y_absv_r": -0.845,
    "Y_absr_r": -3.450,
    "N_v": 0.03130,
    "N_absv_v": 3.95645,
    "N_absr_v": 0.130,
    "N_r": -1.900,
    "N_absv_r": 0.080,
    "N_absr_r": -0.750,
}


def _derivatives(t, s, tau_u, tau_r, gain, p):
    _, _, psi, u, v, r = s
    m11 = p["m"] - p["X_udot"]
    m22 = p["m"] - p["Y_vdot"]
    m23 = p["m"] * p["xg"] - p["Y_rdot"]
    m32 = p["m"] * p["xg"] - p["N_vdot"]
    m33 = p["Iz"] - p["N_rdot"]
    c13 = -m22 * v - m23 * r
    c23 = m11 * u
    au, av, ar = abs(u), abs(v), abs(r)
    d11 = -p["X_u"] - p["X_absu_u"] * au - p["X_uuu"] * u * u
    d22 = -p["Y_v"] - p["Y_absv_v"] * av - p["Y_absr_v"] * ar
    d23 = -p["Y_r"] - p["Y_absv_r"] * av - p["Y_absr_r"] * ar
    d32 = -p["N_v"] - p["N_absv_v"] * av - p["N_absr_v"] * ar
    d33 = -p["N_r"] - p["N_absv_r"] * av - p["N_absr_r"] * ar
    tw_u = -2 * math.cos(0.5 * t) * math.cos(t) + 0.3 * math.cos(0.5 * t) * math.sin(0.5 * t) - 3
    tw_v = 0.01 * math.sin(0.1 * t)
    tw_r = 0.6 * math.sin(1.1 * t) * math.cos(0.3 * t)
    f_u = tau_u - c13 * r - d11 * u + gain * tw_u
    f_v = -c23 * r - (d22 * v + d23 * r) + gain * tw_v
    f_r = tau_r + c13 * u + c23 * v - (d32 * v + d33 * r) + gain * tw_r
    det = m22 * m33 - m23 * m32  # [m22 m23; m32 m33] [v' r'] = [f_v f_r], by Cramer's rule
    return (
        u * math.cos(psi) - v * math.sin(psi),
        u * math.sin(psi) + v * math.cos(psi),
        r,
        f_u / m11,
        (m33 * f_v - m23 * f_r) / det,
        (m22 * f_r - m32 * f_v) / det,
    )


def _axpy(s, a, k):
    return tuple(si + a * ki for si, ki in zip(s, k, strict=True))


@functools.cache
def rk4_reference(tau_u, tau_r, gain, initial=ZERO, set_a=False, h=1e-3) -> np.ndarray:
    """Classic RK4 at ``h``, sampled at TIMES; rows are times, columns STATES."""
    p = SET_B | SET_A_DAMPING if set_a else SET_B

    def f(t, s):
        return _derivatives(t, s, tau_u, tau_r, gain, p)

    s = initial
    per_sample = round(STEP / h)
    out = [s]
    for n in range(len(TIMES) - 1):
        for i in range(per_sample):
            t = (n * per_sample + i) * h
            k1 = f(t, s)
            k2 = f(t + h / 2, _axpy(s, h / 2, k1))
            k3 = f(t + h / 2, _axpy(s, h / 2, k2))
            k4 = f(t + h, _axpy(s, h, k3))
            incr = (a + 2 * b + 2 * c + d for a, b, c, d in zip(k1, k2, k3, k4, strict=True))
            s = _axpy(s, h / 6, tuple(incr))
        out.append(s)
    return np.array(out)


@functools.cache
def modelica_run(tau_u, tau_r, gain, initial=ZERO, set_a=False) -> np.ndarray:
    """Modelica trajectory at TIMES, cached so both FMI versions compare against one run."""
    damping = SET_A_DAMPING if set_a else None
    res = simulate_modelica(T_END, TIMES, tau_u, tau_r, gain, initial, parameters=damping)
    return np.column_stack([res[k] for k in STATES])


CASES = [
    pytest.param(tu, tr, g, ZERO, id=f"tau=({tu:g},{tr:g})-gain={g:g}")
    for tu, tr in THRUSTS
    for g in GAINS
] + [pytest.param(20.0, 5.0, 1.0, INITIAL, id="tau=(20,5)-gain=1-initial")]


def _worst(actual: np.ndarray, expected: np.ndarray) -> tuple[float, str]:
    err = np.abs(actual - expected)
    k, j = np.unravel_index(np.argmax(err), err.shape)
    per_state = ", ".join(f"{s}={e:.2e}" for s, e in zip(STATES, err.max(axis=0), strict=True))
    return float(err.max()), f"worst {STATES[j]} at t={TIMES[k]:.1f}; per state: {per_state}"


def test_vessel_model_is_balanced_with_the_contract_names():
    model = compiled_model("CDRLOA.Vessel")
    structure = model.structure()
    assert structure.is_balanced and structure.is_matched
    assert list(model.states.names) == list(STATES)
    assert list(model.inputs.names) == ["tau_u", "tau_r"]
    values = {p.name: p.value for p in model.parameters}
    assert {k: values[k] for k in SET_B} == SET_B
    assert values["disturbance_gain"] == 1.0
    assert all(values[f"{s}_start"] == 0.0 for s in STATES)


def test_set_a_preset_changes_only_the_damping():
    values = {p.name: p.value for p in compiled_model("CDRLOA.VesselSetA").parameters}
    assert {k: values[k] for k in SET_B} == SET_B | SET_A_DAMPING


def test_with_params_overrides_the_wrapper():
    # DESIGN.md relies on this. The initial state goes through parameters because rumoca
    # silently ignores simulate(start=...) / with_start() for a start bound to a parameter.
    model = compiled_model().with_params(thrust_u=20.0, thrust_r=5.0, gain=0.0, u0=0.8)
    result = model.simulate(t=(0.0, T_END), dt=STEP, config=sim_config())
    expected = rk4_reference(20.0, 5.0, 0.0, (0.0, 0.0, 0.0, 0.8, 0.0, 0.0))
    actual = np.column_stack([result[f"vessel.{s}"] for s in STATES])
    err, where = _worst(actual, expected)
    assert err < REF_TOL, where


@pytest.mark.parametrize("tau_u, tau_r, gain, initial", CASES)
def test_modelica_matches_independent_rk4(tau_u, tau_r, gain, initial):
    expected = rk4_reference(tau_u, tau_r, gain, initial)
    err, where = _worst(modelica_run(tau_u, tau_r, gain, initial), expected)
    assert err < REF_TOL, where


def test_modelica_set_a_matches_independent_rk4():
    expected = rk4_reference(20.0, 5.0, 1.0, set_a=True)
    err, where = _worst(modelica_run(20.0, 5.0, 1.0, set_a=True), expected)
    assert err < REF_TOL, where


@pytest.mark.parametrize("fmu_fixture", FMU_FIXTURES)
def test_c_fmu_interface_matches_modelica(request, fmu_fixture):
    from fmpy import read_model_description

    md = read_model_description(str(request.getfixturevalue(fmu_fixture)))
    fmu = {
        (v.causality, v.name): (v.unit, None if v.causality != "parameter" else float(v.start))
        for v in md.modelVariables
        if v.causality in ("parameter", "input", "output")
    }
    fmu.pop(("parameter", "integrator_step"), None)  # C only: the fixed RK4 sub-step
    vessel = compiled_model("CDRLOA.Vessel")
    modelica = {("input", v.name): (v.unit, None) for v in vessel.inputs}
    modelica |= {("output", v.name): (v.unit, None) for v in vessel.states}
    # The FMU takes the initial state through reset(), not *_start parameters.
    modelica |= {
        ("parameter", p.name): (p.unit, p.value)
        for p in vessel.parameters
        if p.kind == "tunable" and not p.name.endswith("_start")
    }
    assert fmu == modelica


@pytest.mark.parametrize("fmu_fixture", FMU_FIXTURES)
@pytest.mark.parametrize("tau_u, tau_r, gain, initial", CASES)
def test_c_fmu_matches_modelica(request, fmu_fixture, tau_u, tau_r, gain, initial):
    from cdrloa.plant.vessel import Plant

    fmu = request.getfixturevalue(fmu_fixture)
    with Plant(fmu, step_size=STEP, parameters={"disturbance_gain": gain}) as plant:
        rows = [plant.reset(initial_state=dict(zip(STATES, initial, strict=True))).copy()]
        for _ in TIMES[1:]:
            rows.append(plant.step(tau_u, tau_r).copy())
        assert plant.time == pytest.approx(T_END)
    err, where = _worst(np.array(rows), modelica_run(tau_u, tau_r, gain, initial))
    assert err < FMU_TOL, where


@pytest.mark.parametrize("fmu_fixture", FMU_FIXTURES)
def test_c_fmu_with_set_a_matches_modelica_vessel_set_a(request, fmu_fixture):
    from cdrloa.plant.vessel import SET_A, Plant

    assert SET_A == SET_A_DAMPING  # the Python preset is the Modelica one
    fmu = request.getfixturevalue(fmu_fixture)
    with Plant(fmu, step_size=STEP, parameters={"disturbance_gain": 1.0, **SET_A}) as plant:
        rows = [plant.reset().copy()] + [plant.step(20.0, 5.0).copy() for _ in TIMES[1:]]
    err, where = _worst(np.array(rows), modelica_run(20.0, 5.0, 1.0, set_a=True))
    assert err < FMU_TOL, where
