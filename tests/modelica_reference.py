"""Simulate the Modelica vessel (``modelica/CDRLOA``) with rumoca, as a reference for the C FMU.

rumoca cannot drive top-level inputs, so the runs go through ``CDRLOA.Tests.ConstantThrust``,
which binds the thrusts, the disturbance gain and the initial state to parameters that
``Model.simulate(params=...)`` overrides per run without recompiling.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

MODELICA_ROOT = Path(__file__).resolve().parents[1] / "modelica"
PACKAGE_FILE = MODELICA_ROOT / "CDRLOA" / "package.mo"
WRAPPER = "CDRLOA.Tests.ConstantThrust"
STATES = ("x", "y", "psi", "u", "v", "r")
# Wrapper parameters holding the initial state, in STATES order.
INITIAL_STATE_PARAMS = ("x0", "y0", "psi0", "u0", "v0", "r0")

# The explicit adaptive RK at rtol 1e-10 / atol 1e-12 agrees with a 1e-3 s RK4 to < 1e-9 over
# 20 s; rumoca's default (auto = BDF, loose tolerances) is off by ~2e-5, too close to the 1e-4
# budget of the C-vs-Modelica tests. It costs ~20 ms per 20 s run.
SOLVER = "rk-like"
RTOL = 1e-10
ATOL = 1e-12
# Output grid: rumoca only samples on a uniform grid, so other times are linearly interpolated
# (error <= dt^2/8 * max|state''|, ~1e-7 here); times on the grid are sampled exactly.
OUTPUT_DT = 1e-3


def _rumoca():
    try:
        import rumoca
    except ImportError as exc:  # a missing reference must fail, not skip, the agreement tests
        raise RuntimeError(
            "the Modelica reference needs the 'rumoca' package (pip install 'rumoca>=0.10', "
            "part of the dev extra)"
        ) from exc
    return rumoca


@functools.cache
def compiled_model(model: str = WRAPPER):
    """Compile ``model`` from the CDRLOA package once per process; raise if it does not compile."""
    rumoca = _rumoca()
    # An absolute root matters: with a relative one, a second load in the same session reports
    # every class as a duplicate of itself.
    session = rumoca.Session(roots=[str(MODELICA_ROOT)])
    try:
        compiled = session.load(str(PACKAGE_FILE), model=model)
    except rumoca.RumocaError as exc:
        # The stubs promise .diagnostics, but 0.10.2 puts them only in the message.
        diagnostics = getattr(exc, "diagnostics", ())
        details = "\n".join(f"  {d.level}: {d.message}" for d in diagnostics)
        raise RuntimeError(
            f"rumoca {rumoca.version()} could not compile {model} from {MODELICA_ROOT}: {exc}\n"
            f"{details}"
        ) from exc
    structure = compiled.structure()
    if not structure.is_balanced:
        raise RuntimeError(
            f"{model} is not balanced: {structure.n_equations} equations for "
            f"{structure.n_unknowns} unknowns"
        )
    return compiled


def sim_config():
    """The rumoca solver settings used here (see SOLVER, RTOL, ATOL)."""
    return _rumoca().SimConfig(solver=SOLVER, rtol=RTOL, atol=ATOL)


def simulate_modelica(
    t_end: float,
    times: Sequence[float] | np.ndarray,
    thrust_u: float,
    thrust_r: float,
    gain: float,
    initial_state: Mapping[str, float] | Sequence[float] | None = None,
    parameters: Mapping[str, float] | None = None,
) -> dict[str, np.ndarray]:
    """Simulate the vessel under constant thrust on [0, t_end] and sample it at ``times``.

    ``initial_state`` is a mapping over (a subset of) x, y, psi, u, v, r, or a sequence of all
    six in that order; missing states start at 0. ``parameters`` overrides CDRLOA.Vessel
    parameters by their plain names (e.g. ``{"X_u": -0.72253}``). Returns one array per state.
    """
    model = compiled_model()
    times = np.asarray(times, dtype=float)
    if times.size and (times.min() < 0.0 or times.max() > t_end * (1 + 1e-12)):
        raise ValueError(
            f"times must lie in [0, t_end={t_end}], got [{times.min()}, {times.max()}]"
        )

    params = {"thrust_u": thrust_u, "thrust_r": thrust_r, "gain": gain}
    params.update(_initial_state_params(initial_state))
    params.update(_vessel_params(model, parameters or {}))

    result = model.simulate(t=(0.0, t_end), dt=OUTPUT_DT, config=sim_config(), params=params)
    grid = np.asarray(result.time)
    if not np.isclose(grid[-1], t_end):
        raise RuntimeError(
            f"rumoca stopped at t={grid[-1]} of {t_end} (termination: {result.termination})"
        )
    return {s: np.interp(times, grid, np.asarray(result[f"vessel.{s}"])) for s in STATES}


def _initial_state_params(initial_state) -> dict[str, float]:
    if initial_state is None:
        return {}
    if isinstance(initial_state, Mapping):
        unknown = set(initial_state) - set(STATES)
        if unknown:
            raise ValueError(f"unknown state(s) {sorted(unknown)}; expected some of {STATES}")
        return {
            p: float(initial_state[s])
            for s, p in zip(STATES, INITIAL_STATE_PARAMS, strict=True)
            if s in initial_state
        }
    values = [float(v) for v in initial_state]
    if len(values) != len(STATES):
        raise ValueError(f"initial_state needs {len(STATES)} values {STATES}, got {len(values)}")
    return dict(zip(INITIAL_STATE_PARAMS, values, strict=True))


def _vessel_params(model, parameters: Mapping[str, float]) -> dict[str, float]:
    # The wrapper already binds these; overriding them here would give two ways to set one value.
    bound = {"disturbance_gain": "gain"} | {f"{s}_start": "initial_state" for s in STATES}
    available = {
        n.removeprefix("vessel.") for n in model.parameters.names if n.startswith("vessel.")
    }
    out = {}
    for name, value in parameters.items():
        if name in bound:
            raise ValueError(f"set {name!r} through the {bound[name]!r} argument")
        if name not in available:
            raise ValueError(f"unknown CDRLOA.Vessel parameter {name!r}")
        out[f"vessel.{name}"] = float(value)
    return out
