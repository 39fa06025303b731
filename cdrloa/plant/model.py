"""The vessel's dynamics in numpy: the FMU's equations, for planning and for checks.

The same equations as ``fmu_build/vessel/vessel.c`` (and ``modelica/``): the mass matrix M,
Coriolis C(nu), damping D(nu) and the kinematics, plus the generalised force of a disturbance:
a constant one (what the model-predictive controller estimates from its observations) or a
function of time (``eq11_disturbance`` times a gain: the FMU's own). The coefficients are the
FMU's own (``from_plant``: its defaults and its overrides)."""

from __future__ import annotations

import math

import numpy as np

# the FMU parameters the equations read
COEFFICIENTS = tuple(
    "m Iz xg X_udot Y_vdot Y_rdot N_vdot N_rdot X_u X_absu_u X_uuu Y_v Y_absv_v Y_absr_v Y_r "
    "Y_absv_r Y_absr_r N_v N_absv_v N_absr_v N_r N_absv_r N_absr_r".split()
)


def eq11_disturbance(t: float) -> tuple[float, float, float]:
    """The paper's eq. (11) disturbance force (surge N, sway N, yaw N·m) at time ``t``: what the
    FMU adds, times its ``disturbance_gain``."""
    return (
        -2.0 * math.cos(0.5 * t) * math.cos(t) + 0.3 * math.cos(0.5 * t) * math.sin(0.5 * t) - 3.0,
        0.01 * math.sin(0.1 * t),
        0.6 * math.sin(1.1 * t) * math.cos(0.3 * t),
    )


class VesselModel:
    """The FMU's calm-water equations (``fmu_build/vessel/vessel.c``), vectorised: RK4 over
    arrays of states (x, y, psi, u, v, r), or over plain floats.

    ``step`` is one RK4 step of ``h`` (the model-predictive controller takes one per 0.5 s
    control interval); ``advance`` splits an interval into the FMU's equal sub-steps, which
    reproduces the FMU's trajectory (``tests/test_vessel_model.py``)."""

    def __init__(self, coefficients: dict[str, float]):
        p = self.p = coefficients
        self.m11 = p["m"] - p["X_udot"]
        self.m22 = p["m"] - p["Y_vdot"]
        self.m23 = p["m"] * p["xg"] - p["Y_rdot"]
        self.m32 = p["m"] * p["xg"] - p["N_vdot"]
        self.m33 = p["Iz"] - p["N_rdot"]
        det = self.m22 * self.m33 - self.m23 * self.m32
        if not (self.m11 > 0 and self.m22 > 0 and det > 0):
            raise ValueError("the FMU's mass matrix is not positive definite")
        self._v_from = (self.m33 / det, -self.m23 / det)  # v_dot from the sway and yaw forces
        self._r_from = (-self.m32 / det, self.m22 / det)

    @classmethod
    def from_plant(cls, plant) -> VesselModel:
        """The coefficients the plant's FMU runs with: its defaults and the overrides."""
        missing = [n for n in COEFFICIENTS if n not in plant.variables]
        if missing:
            raise ValueError(f"the FMU lacks the vessel-model parameters {missing}")
        values = {n: float(plant.variables[n].start) for n in COEFFICIENTS}
        values.update({n: float(v) for n, v in plant.parameters.items() if n in values})
        return cls(values)

    def derivatives(self, psi, u, v, r, tau_u, tau_r, disturbance):
        p = self.p
        au, av, ar = np.abs(u), np.abs(v), np.abs(r)
        c13 = -self.m22 * v - self.m23 * r
        c23 = self.m11 * u
        surge = tau_u - c13 * r + (p["X_u"] + p["X_absu_u"] * au + p["X_uuu"] * u * u) * u
        sway = (
            -c23 * r
            + (p["Y_v"] + p["Y_absv_v"] * av + p["Y_absr_v"] * ar) * v
            + (p["Y_r"] + p["Y_absv_r"] * av + p["Y_absr_r"] * ar) * r
        )
        yaw = (
            tau_r
            + c13 * u
            + c23 * v
            + (p["N_v"] + p["N_absv_v"] * av + p["N_absr_v"] * ar) * v
            + (p["N_r"] + p["N_absv_r"] * av + p["N_absr_r"] * ar) * r
        )
        surge, sway, yaw = surge + disturbance[0], sway + disturbance[1], yaw + disturbance[2]
        c, s = np.cos(psi), np.sin(psi)
        return (
            u * c - v * s,
            u * s + v * c,
            r,
            surge / self.m11,
            self._v_from[0] * sway + self._v_from[1] * yaw,
            self._r_from[0] * sway + self._r_from[1] * yaw,
        )

    def step(self, state, tau_u, tau_r, h, disturbance=(0.0, 0.0, 0.0), t: float = 0.0):
        """One RK4 step of ``h`` s from time ``t``; ``state`` is a tuple of six arrays (or
        floats). ``disturbance``: a generalised force (surge, sway, yaw), or a function of time
        giving one (evaluated where RK4 evaluates the derivatives, as the FMU does)."""

        def at(k, a):  # state + a * k, in the velocities that the derivatives read
            return (
                state[2] + a * k[2],
                state[3] + a * k[3],
                state[4] + a * k[4],
                state[5] + a * k[5],
            )

        if callable(disturbance):
            d0, d1, d2 = disturbance(t), disturbance(t + 0.5 * h), disturbance(t + h)
        else:
            d0 = d1 = d2 = disturbance
        k1 = self.derivatives(*state[2:], tau_u, tau_r, d0)
        k2 = self.derivatives(*at(k1, 0.5 * h), tau_u, tau_r, d1)
        k3 = self.derivatives(*at(k2, 0.5 * h), tau_u, tau_r, d1)
        k4 = self.derivatives(*at(k3, h), tau_u, tau_r, d2)
        w = h / 6.0
        return tuple(
            s0 + w * (a + 2.0 * (b + c) + d)
            for s0, a, b, c, d in zip(state, k1, k2, k3, k4, strict=True)
        )

    def advance(
        self,
        state,
        tau_u,
        tau_r,
        h: float,
        *,
        sub_step: float = 0.01,
        disturbance=(0.0, 0.0, 0.0),
        t: float = 0.0,
    ):
        """``state`` after ``h`` s from time ``t`` under constant thrusts, in the FMU's way:
        ``ceil(h / sub_step)`` equal RK4 steps (``sub_step``: the FMU's ``integrator_step``)."""
        n = max(1, math.ceil(h / sub_step - 1e-9))
        dt = h / n
        for i in range(n):
            state = self.step(state, tau_u, tau_r, dt, disturbance, t + i * dt)
        return state

    def force(self, du: float, dv: float, dr: float) -> tuple[float, float, float]:
        """The generalised force M nu_dot behind the velocity rates (du, dv, dr)."""
        return (self.m11 * du, self.m22 * dv + self.m23 * dr, self.m32 * dv + self.m33 * dr)
