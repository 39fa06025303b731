"""The vessel FMU as a plant: instantiate once, ``reset()`` between episodes. The plants of one
FMU file in a process share its extraction and loaded library (``cdrloa.fmi.fmu``), each with
instance memory of its own, so a batch of 128 plants opens in a few tens of milliseconds.

``Plant`` is the vessel-specific part over the generic ``cdrloa.fmi.fmu.FMU``: it knows the state
``x, y, psi, u, v, r`` and the inputs ``tau_u, tau_r``, and keeps one port for each, so
``Plant.step`` is the FMU's hot path (set inputs, do step, get outputs on arrays allocated once,
through the ctypes handles fmpy loaded) with nothing added.

FMU status codes become Python exceptions carrying the FMU's own log message, which names the
offending variable and value. The plant's exception classes *are* the generic ones
(``PlantError is FMUError`` and so on), so ``except PlantError`` catches everything the FMU
layer raises and ``except FMUError`` everything a plant raises:

- ``PlantInputError`` (also a ``ValueError``): a value the FMU rejected (NaN/Inf, out of range,
  unknown variable) or a bad argument. A rejected ``step`` changes nothing and stepping can go
  on; a rejected ``reset`` keeps the parameters of the last good reset, but the FMU is left
  uninitialised, so call ``reset()`` again before stepping.
- ``PlantDiverged``: the integration blew up inside a step (FMI ``Discard``); the simulation is
  terminated until the next ``reset()``; ``time`` and ``state`` are those of the last good step.
- ``PlantError``: any other failed FMI call (wrong call sequence, invalid parameter set) and use
  after ``close()``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from ..fmi import builder as fmu_builder
from ..fmi.fmu import FMU, STATUS_NAMES, FMUDiverged, FMUError, FMUFileError, FMUInputError

__all__ = [
    "INPUTS",
    "OUTPUTS",
    "SET_A",
    "STATUS_NAMES",
    "Plant",
    "PlantDiverged",
    "PlantError",
    "PlantInputError",
]

# CyberShip II damping identified by Skjetne et al. (2004), "Nonlinear ship manoeuvering model:
# identification and adaptive control with experiments for a model ship", MIC 25(1). The FMU's
# defaults are "Set B"; pass ``parameters=SET_A`` for this alternative (the same masses).
SET_A = {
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

OUTPUTS = ("x", "y", "psi", "u", "v", "r")
INPUTS = ("tau_u", "tau_r")


def _check_vessel_variables(path: Path, variables: Mapping) -> None:
    """``FMUFileError`` naming the file unless it has the vessel's state as outputs and its
    thrusts as inputs (e.g. a Controller.fmu, whose inputs are the state, given as the
    vessel)."""
    wrong = [
        f"{name} ({'missing' if name not in variables else variables[name].causality})"
        for names, causality in ((OUTPUTS, "output"), (INPUTS, "input"))
        for name in names
        if name not in variables or variables[name].causality != causality
    ]
    if wrong:
        raise FMUFileError(
            f"{path} is not a vessel FMU: it needs outputs {', '.join(OUTPUTS)} and inputs "
            f"{', '.join(INPUTS)}; wrong: {', '.join(wrong)} (build the vessel with "
            "`cdrloa build-fmu`)"
        )


# one exception hierarchy for the FMU layer and the plant (see the module docstring)
PlantError = FMUError
PlantInputError = FMUInputError
PlantDiverged = FMUDiverged


class Plant:
    """One vessel FMU instance (FMI 2.0 or 3.0 co-simulation) with a fast stepping loop.

    ``fmu_path`` defaults to the library's own FMU build (built on first use).

    ``parameters`` are FMU parameters (``disturbance_gain``, ``integrator_step``, vessel
    coefficients such as ``m`` or ``X_u``); they persist across ``reset()`` calls.

    ``fmu`` is the underlying ``cdrloa.fmi.fmu.FMU`` (for other variables or a co-simulation
    master that steps several FMUs).
    """

    def __init__(
        self,
        fmu_path: str | Path | None = None,
        *,
        step_size: float = 0.1,
        parameters: Mapping[str, float] | None = None,
        instance_name: str = "vessel",
    ):
        path = Path(fmu_path) if fmu_path is not None else fmu_builder.ensure_fmu()
        if not path.is_file():
            raise FileNotFoundError(
                f"vessel FMU not found at {path}; build it with `cdrloa build-fmu --out {path}`"
            )
        self.fmu = FMU(path, instance_name=instance_name, logger_name="cdrloa.plant")
        try:
            _check_vessel_variables(path, self.fmu.variables)
            self.fmu.set_parameters(parameters or {})  # after the check: it names the file
            self.fmu.step_size = step_size
            self._inputs = self.fmu.port(INPUTS)
            self._outputs = self.fmu.port(OUTPUTS)
            self.reset()
        except BaseException:
            self.fmu.close()
            raise

    # --- what the FMU knows ---------------------------------------------------------------

    @property
    def fmu_path(self) -> Path:
        return self.fmu.path

    @property
    def model_description(self):
        """fmpy's ``ModelDescription`` of the FMU."""
        return self.fmu.model_description

    @property
    def fmi_version(self) -> int:
        return self.fmu.fmi_version

    @property
    def variables(self) -> dict:
        """Name -> fmpy ``ModelVariable``."""
        return self.fmu.variables

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return self.fmu.parameter_names

    @property
    def step_size(self) -> float:
        """The default communication step of ``step()``; must be positive and finite."""
        return self.fmu.step_size

    @step_size.setter
    def step_size(self, value: float) -> None:
        self.fmu.step_size = value

    @property
    def time(self) -> float:
        return self.fmu.time

    @property
    def parameters(self) -> dict[str, float]:
        """The parameter overrides applied at every reset (FMU defaults for the rest)."""
        return self.fmu.parameters

    def set_parameters(self, parameters: Mapping[str, float]) -> None:
        """Stores parameter overrides, checked against the model description's ranges; they
        take effect at the next ``reset()``."""
        self.fmu.set_parameters(parameters)

    # --- simulation -----------------------------------------------------------------------

    def reset(
        self,
        initial_state: Mapping[str, float] | Sequence[float] | None = None,
        *,
        parameters: Mapping[str, float] | None = None,
    ) -> np.ndarray:
        """Starts a new simulation at t = 0 from ``initial_state`` (default: all zero).

        ``initial_state`` is a mapping over ``x, y, psi, u, v, r`` (missing ones are 0) or a
        sequence of six values in that order. Returns the state as a read-only view.
        """
        state = _state_mapping(initial_state)
        if parameters:
            self.fmu.set_parameters(parameters)
        self.fmu.reset(state)  # restores the last good parameters if it fails
        return self.fmu.get(self._outputs)

    def step(self, tau_u: float, tau_r: float, dt: float | None = None) -> np.ndarray:
        """Applies (tau_u [N], tau_r [N·m]) for one communication step; returns the new state.

        The returned array is a read-only view that the next call overwrites; copy it to keep.
        """
        inputs = self._inputs.buffer
        try:
            inputs[0] = tau_u
            inputs[1] = tau_r
        except TypeError:
            raise PlantInputError(
                f"tau_u, tau_r = {tau_u!r}, {tau_r!r}: both must be numbers"
            ) from None
        fmu = self.fmu
        fmu.set(self._inputs)
        try:
            fmu.do_step(dt)
        except FMUDiverged:
            self._read_state_after_divergence()
            raise
        return fmu.get(self._outputs)

    def _read_state_after_divergence(self) -> None:
        try:  # the FMU keeps the state of its last good time
            self.fmu.get(self._outputs)
        except FMUError:
            pass  # keep the state of the last step; the divergence is what to report

    @property
    def state(self) -> np.ndarray:
        """Current ``[x, y, psi, u, v, r]`` (read-only view)."""
        return self._outputs.view

    def get(self, name: str) -> float:
        """Reads any FMU variable by name."""
        return self.fmu.get_value(name)

    # --- life cycle -----------------------------------------------------------------------

    def close(self) -> None:
        self.fmu.close()

    def __enter__(self) -> Plant:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        fmu = getattr(self, "fmu", None)  # absent if the constructor failed early
        if fmu is not None:
            try:
                fmu.close()
            except Exception:
                pass


def _state_mapping(initial_state) -> dict[str, float]:
    if initial_state is None:
        return {}
    if isinstance(initial_state, Mapping):
        unknown = [k for k in initial_state if k not in OUTPUTS]
        if unknown:
            raise PlantInputError(f"initial_state has unknown keys {unknown}; use {OUTPUTS}")
        return dict(initial_state)
    values = list(initial_state)
    if len(values) != len(OUTPUTS):
        raise PlantInputError(
            f"initial_state needs {len(OUTPUTS)} values {OUTPUTS}, got {len(values)}"
        )
    return dict(zip(OUTPUTS, values, strict=True))
