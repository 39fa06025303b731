"""cdrloa.plant.model: the numpy vessel model steps as the FMU does (calm water).

Both integrate the same equations with the same classical RK4 in equal sub-steps of the FMU's
``integrator_step`` (0.01 s): stepped alike, they differ only by floating-point rounding (the
C and numpy expressions add in other orders). Measured here: <= 2e-15 over one 0.5 s interval
and <= 4e-14 over a 25 s episode rolled out on the model alone. The tolerances (1e-12 per
interval, 1e-9 per episode) sit three to four orders of magnitude above that, room for another
libm or compiler, and far below anything a controller could notice (a millimetre is 1e-3).

The model-predictive controller takes one RK4 step per 0.5 s interval instead (h = 0.5 s, 50
times coarser): a local error of order h^5 times the dynamics' fifth derivative, measured
<= 0.06 m/s or rad/s in the velocities over these states. That is checked too, with a bound of
0.1, as the model error the controller plans with (it estimates and adds the residual force)."""

from __future__ import annotations

import numpy as np
import pytest

from cdrloa.plant import SET_A, Plant
from cdrloa.plant.model import COEFFICIENTS, VesselModel, eq11_disturbance

INTERVAL = 0.5
STEPS = 50


def _episodes(plant: Plant, rng: np.random.Generator, n: int):
    """``n`` episodes from varied states under varied thrusts: (state, tau_u, tau_r, next)."""
    for _ in range(n):
        start = {
            "x": rng.uniform(-5, 5),
            "y": rng.uniform(-5, 5),
            "psi": rng.uniform(-3, 3),
            "u": rng.uniform(-0.5, 1.5),
            "v": rng.uniform(-0.3, 0.3),
            "r": rng.uniform(-0.5, 0.5),
        }
        state = plant.reset(start).copy()
        tau_u, steps = 0.0, []
        for _ in range(STEPS):
            tau_u = float(np.clip(tau_u + rng.choice([-5.0, 5.0]), -10.0, 30.0))
            tau_r = float(rng.choice([-5.0, 5.0]))
            after = plant.step(tau_u, tau_r).copy()
            steps.append((state, tau_u, tau_r, after))
            state = after
        yield steps


@pytest.mark.parametrize("parameters", [{}, SET_A], ids=["set-B", "set-A"])
def test_the_model_steps_as_the_fmu_does(vessel_fmu, parameters):
    rng = np.random.default_rng(0)
    with Plant(
        vessel_fmu, step_size=INTERVAL, parameters={"disturbance_gain": 0.0, **parameters}
    ) as plant:
        model = VesselModel.from_plant(plant)
        assert model.p["X_u"] == float(plant.parameters.get("X_u", plant.variables["X_u"].start))
        worst = {"interval": 0.0, "episode": 0.0, "coarse": 0.0}
        for steps in _episodes(plant, rng, 8):
            alone = tuple(steps[0][0])
            for state, tau_u, tau_r, after in steps:
                one = np.array(model.advance(tuple(state), tau_u, tau_r, INTERVAL))
                alone = model.advance(alone, tau_u, tau_r, INTERVAL)
                coarse = np.array(model.step(tuple(state), tau_u, tau_r, INTERVAL))
                worst["interval"] = max(worst["interval"], np.max(np.abs(one - after)))
                worst["episode"] = max(worst["episode"], np.max(np.abs(np.array(alone) - after)))
                worst["coarse"] = max(worst["coarse"], np.max(np.abs(coarse - after)[3:]))
    assert worst["interval"] <= 1e-12, worst
    assert worst["episode"] <= 1e-9, worst
    assert 1e-4 < worst["coarse"] <= 0.1, worst  # the coarse step is a real approximation


def test_with_the_eq11_disturbance_too(vessel_fmu):
    """The time-varying disturbance, evaluated where RK4 evaluates the derivatives, as in C."""
    rng = np.random.default_rng(1)
    with Plant(vessel_fmu, step_size=INTERVAL, parameters={"disturbance_gain": 1.0}) as plant:
        model = VesselModel.from_plant(plant)
        for steps in _episodes(plant, rng, 3):
            alone, t = tuple(steps[0][0]), 0.0
            for _, tau_u, tau_r, after in steps:
                alone = model.advance(
                    alone, tau_u, tau_r, INTERVAL, disturbance=eq11_disturbance, t=t
                )
                t += INTERVAL
                assert np.max(np.abs(np.array(alone) - after)) <= 1e-9


def test_the_model_reads_the_fmus_coefficients_and_overrides(vessel_fmu):
    with Plant(vessel_fmu, parameters={"m": 30.0}) as plant:
        model = VesselModel.from_plant(plant)
    assert model.p["m"] == 30.0 and set(model.p) == set(COEFFICIENTS)
    assert model.m11 == pytest.approx(30.0 - model.p["X_udot"])


def test_arrays_of_states_step_each_as_alone():
    model = VesselModel({name: 0.0 for name in COEFFICIENTS} | {"m": 23.8, "Iz": 1.76})
    states = tuple(np.array([0.0, 1.0]) for _ in range(3)) + tuple(
        np.array([a, b]) for a, b in ((0.2, 1.0), (0.0, 0.1), (0.1, -0.2))
    )
    both = model.step(states, np.array([5.0, 10.0]), np.array([1.0, -1.0]), 0.5)
    for i, (tau_u, tau_r) in enumerate(((5.0, 1.0), (10.0, -1.0))):
        one = model.step(tuple(float(a[i]) for a in states), tau_u, tau_r, 0.5)
        assert np.allclose([b[i] for b in both], one, rtol=0, atol=1e-15)
