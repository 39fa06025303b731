"""The vessel FMU as a plant: extract once, instantiate once, ``reset()`` between episodes.

``Plant.step`` is the hot path. It calls the standard FMI functions (set inputs, do step, get
outputs) through the ctypes handles fmpy loaded, on arrays allocated once, instead of fmpy's
convenience API which allocates new ctypes arrays on every call.

FMU status codes become Python exceptions carrying the FMU's own log message, which names the
offending variable and value:

- ``PlantInputError`` (also a ``ValueError``): a value the FMU rejected (NaN/Inf, out of range,
  unknown variable) or a bad argument. A rejected ``step`` changes nothing and stepping can go
  on; a rejected ``reset`` keeps the parameters of the last good reset, but the FMU is left
  uninitialised, so call ``reset()`` again before stepping.
- ``PlantDiverged``: the integration blew up inside a step (FMI ``Discard``); the simulation is
  terminated until the next ``reset()``.
- ``PlantError``: any other failed FMI call (wrong call sequence, invalid parameter set).
"""

from __future__ import annotations

import ctypes
import logging
import math
import shutil
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
from fmpy.fmi3 import FMU3Slave

from . import fmi2_logging
from .fmu_builder import ensure_fmu

# CyberShip II damping identified by Skjetne et al. (2004), "Nonlinear ship manoeuvering model:
# identification and adaptive control with experiments for a model ship", MIC 25(1). The FMU's
# defaults are "Set B"; pass ``parameters=SET_A`` for this alternative (the same masses).
SET_A = {
    "X_u": -0.72253, "X_absu_u": -1.32742, "X_uuu": -5.86643, "Y_v": -0.88965,
    "Y_absv_v": -36.47287, "Y_absr_v": -0.805, "Y_r": -7.250, "Y_absv_r": -0.845,
    "Y_absr_r": -3.450, "N_v": 0.03130, "N_absv_v": 3.95645, "N_absr_v": 0.130,
    "N_r": -1.900, "N_absv_r": 0.080, "N_absr_r": -0.750,
}  # fmt: skip

OUTPUTS = ("x", "y", "psi", "u", "v", "r")
INPUTS = ("tau_u", "tau_r")
STATUS_NAMES = ("OK", "Warning", "Discard", "Error", "Fatal", "Pending")
# how the glue's messages say that a value or argument was rejected (fmu_build/glue/glue.c)
_REJECTION_PHRASES = (
    "is not a finite number", "is out of range", "unknown value reference",
    "communicationStepSize =",
)  # fmt: skip
_log = logging.getLogger("cdrloa.plant")


class PlantError(RuntimeError):
    """An FMI call failed; ``messages`` holds what the FMU logged for it."""

    def __init__(self, message: str, *, function: str = "", status: int = 3, messages=()):
        super().__init__(message)
        self.function = function
        self.status = status
        self.messages = list(messages)


class PlantInputError(PlantError, ValueError):
    """A value or argument was rejected; the value was not applied."""


class PlantDiverged(PlantError):
    """The integration diverged inside a step; ``time`` is the last good time."""

    def __init__(self, message: str, *, time: float, **kwargs):
        super().__init__(message, **kwargs)
        self.time = time


class _FmuLog:
    """Collects the FMU's log messages and forwards them to the ``cdrloa.plant`` logger."""

    def __init__(self, instance_name: str):
        self.instance_name = instance_name
        self.pending: list[str] = []

    def add(self, status: int, category: str, message: str) -> None:
        self.pending.append(message)
        # errors also reach the caller as exceptions, so only warnings are worth a log line
        level = logging.WARNING if status == 1 else logging.DEBUG
        _log.log(level, "[%s] %s: %s", self.instance_name, category, message)

    def take(self) -> list[str]:
        messages, self.pending = self.pending, []
        return messages


class Plant:
    """One vessel FMU instance (FMI 2.0 or 3.0 co-simulation) with a fast stepping loop.

    ``fmu_path`` defaults to the library's own FMU build (built on first use).

    ``parameters`` are FMU parameters (``disturbance_gain``, ``integrator_step``, vessel
    coefficients such as ``m`` or ``X_u``); they persist across ``reset()`` calls.
    """

    def __init__(
        self,
        fmu_path: str | Path | None = None,
        *,
        step_size: float = 0.1,
        parameters: Mapping[str, float] | None = None,
        instance_name: str = "vessel",
    ):
        path = Path(fmu_path) if fmu_path is not None else ensure_fmu()
        if not path.is_file():
            raise FileNotFoundError(
                f"vessel FMU not found at {path}; build it with `cdrloa build-fmu --out {path}`"
            )
        self.step_size = _positive_finite("step_size", step_size)
        self.fmu_path = path
        self.model_description = read_model_description(str(path))
        md = self.model_description
        self.fmi_version = int(md.fmiVersion.split(".")[0])
        if md.coSimulation is None:
            raise PlantError(f"{path} has no co-simulation interface")
        self.variables = {v.name: v for v in md.modelVariables}
        missing = [n for n in (*OUTPUTS, *INPUTS) if n not in self.variables]
        if missing:
            raise PlantError(f"{path} lacks the plant variables {missing}")
        self.parameter_names = tuple(
            v.name for v in md.modelVariables if v.causality == "parameter"
        )
        self._log = _FmuLog(instance_name)
        self._unzip_dir = Path(tempfile.mkdtemp(prefix="cdrloa-plant-"))
        self._closed = True
        try:
            extract(str(path), unzipdir=str(self._unzip_dir))
            self._open(instance_name)
        except BaseException:
            shutil.rmtree(self._unzip_dir, ignore_errors=True)
            raise
        self._closed = False
        self._parameters: dict[str, float] = {}
        self._first_reset = True
        self.time = 0.0
        self.set_parameters(parameters or {})
        self.reset()

    # --- set-up ---------------------------------------------------------------------------

    def _open(self, instance_name: str) -> None:
        md = self.model_description
        kwargs = dict(
            guid=md.guid,
            unzipDirectory=str(self._unzip_dir),
            modelIdentifier=md.coSimulation.modelIdentifier,
            instanceName=instance_name,
        )
        log = self._log
        self._log_key = None
        if self.fmi_version == 2:
            self._fmu = FMU2Slave(**kwargs)
            callbacks, self._log_key = fmi2_logging.callbacks_for(log.add)
            self._callbacks = callbacks  # must outlive the instance
            self._instantiate(lambda: self._fmu.instantiate(callbacks=callbacks))
        else:
            self._fmu = FMU3Slave(**kwargs)

            def log_message(env, status, category, message):
                log.add(status, category.decode(), message.decode(errors="replace"))

            self._instantiate(lambda: self._fmu.instantiate(logMessage=log_message))
        f = self._fmu._functions
        self._component = self._fmu.component
        prefix = "fmi2" if self.fmi_version == 2 else "fmi3"
        self._set = f["fmi2SetReal" if self.fmi_version == 2 else "fmi3SetFloat64"]
        self._get = f["fmi2GetReal" if self.fmi_version == 2 else "fmi3GetFloat64"]
        self._do_step = f[f"{prefix}DoStep"]
        self._reset = f[f"{prefix}Reset"]
        self._exit_init = f[f"{prefix}ExitInitializationMode"]
        self._fns = f

        self._in_vr = (ctypes.c_uint * 2)(*(self.variables[n].valueReference for n in INPUTS))
        self._in_val = (ctypes.c_double * 2)()
        self._out_vr = (ctypes.c_uint * 6)(*(self.variables[n].valueReference for n in OUTPUTS))
        self._out_val = (ctypes.c_double * 6)()
        self._out_np = np.ctypeslib.as_array(self._out_val)
        self._state_view = self._out_np.view()
        self._state_view.flags.writeable = False
        self._one_vr = (ctypes.c_uint * 1)()
        if self.fmi_version == 3:
            self._flags = [ctypes.c_bool() for _ in range(3)]
            self._flag_refs = [ctypes.byref(b) for b in self._flags]
            self._last_time = ctypes.c_double()
            self._last_time_ref = ctypes.byref(self._last_time)

    def _instantiate(self, instantiate) -> None:
        try:
            instantiate()
        except Exception as exc:  # fmpy raises a bare Exception on a NULL instance
            self._fmu.freeLibrary()
            fmi2_logging.release(self._log_key)
            raise PlantError(
                f"could not instantiate {self.fmu_path}: {'; '.join(self._log.take()) or exc}",
                function="instantiate",
            ) from None

    # --- status handling ------------------------------------------------------------------

    def _check(self, function: str, status: int) -> None:
        if status <= 1:  # OK or Warning (already logged)
            return
        messages = self._log.take()
        text = f"{function} returned {STATUS_NAMES[status]}: " + (
            "; ".join(messages) or "the FMU logged no reason"
        )
        if status == 2:
            raise PlantDiverged(
                text, time=self.time, function=function, status=status, messages=messages
            )
        rejected = any(phrase in text for phrase in _REJECTION_PHRASES)
        cls = PlantInputError if rejected else PlantError
        raise cls(text, function=function, status=status, messages=messages)

    def _set_values(self, values: Mapping[str, float], function: str) -> None:
        if not values:
            return
        unknown = [n for n in values if n not in self.variables]
        if unknown:
            raise PlantInputError(
                f"unknown FMU variable(s) {unknown}; known: {sorted(self.variables)}",
                function=function,
            )
        n = len(values)
        vrs = (ctypes.c_uint * n)(*(self.variables[k].valueReference for k in values))
        vals = (ctypes.c_double * n)()
        for i, (name, value) in enumerate(values.items()):
            try:
                vals[i] = float(value)
            except (TypeError, ValueError):
                raise PlantInputError(
                    f"{name} = {value!r} is not a number", function=function
                ) from None
        self._check(function, self._call_set(vrs, n, vals))

    def _call_set(self, vrs, n: int, vals) -> int:
        if self.fmi_version == 2:
            return self._set(self._component, vrs, n, vals)
        return self._set(self._component, vrs, n, vals, n)

    # --- public API -----------------------------------------------------------------------

    @property
    def parameters(self) -> dict[str, float]:
        """The parameter overrides applied at every reset (FMU defaults for the rest)."""
        return dict(self._parameters)

    def set_parameters(self, parameters: Mapping[str, float]) -> None:
        """Stores parameter overrides, checked against the model description's ranges; they
        take effect at the next ``reset()``."""
        not_params = [n for n in parameters if n not in self.parameter_names]
        if not_params:
            raise PlantInputError(
                f"{not_params} are not FMU parameters; parameters are {list(self.parameter_names)}"
            )
        checked = {k: self._checked_value(k, v) for k, v in parameters.items()}
        self._parameters.update(checked)

    def _checked_value(self, name: str, value) -> float:
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise PlantInputError(f"{name} = {value!r} is not a number") from None
        var = self.variables[name]
        lo = float(var.min) if var.min is not None else -math.inf
        hi = float(var.max) if var.max is not None else math.inf
        if not math.isfinite(number):
            raise PlantInputError(f"{name} = {number} is not a finite number")
        if not lo <= number <= hi:
            raise PlantInputError(f"{name} = {number:g} is out of range [{lo:g}, {hi:g}]")
        return number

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
        self._ensure_open()
        state = _state_mapping(initial_state)
        previous = dict(self._parameters)  # the last good reset's (set_parameters checks ranges)
        if parameters:
            self.set_parameters(parameters)
        if not self._first_reset:
            self._check("reset", self._reset(self._component))
        self._first_reset = False
        self.time = 0.0
        try:
            self._set_values(self._parameters, "reset: parameters")
            self._set_values(state, "reset: initial state")
            self._enter_initialization()
            self._check("exitInitializationMode", self._exit_init(self._component))
        except PlantError:
            # keep the parameters that worked; the FMU goes back to a clean instantiated state
            self._parameters = previous
            self._reset(self._component)
            self._log.take()
            raise
        return self.state

    def _enter_initialization(self) -> None:
        f, c = self._fns, self._component
        if self.fmi_version == 2:
            self._check("setupExperiment", f["fmi2SetupExperiment"](c, 0, 0.0, 0.0, 0, 0.0))
            self._check("enterInitializationMode", f["fmi2EnterInitializationMode"](c))
        else:
            status = f["fmi3EnterInitializationMode"](c, False, 0.0, 0.0, False, 0.0)
            self._check("enterInitializationMode", status)
        self._check("getOutputs", self._get_outputs())

    def _get_outputs(self) -> int:
        if self.fmi_version == 2:
            return self._get(self._component, self._out_vr, 6, self._out_val)
        return self._get(self._component, self._out_vr, 6, self._out_val, 6)

    def step(self, tau_u: float, tau_r: float, dt: float | None = None) -> np.ndarray:
        """Applies (tau_u [N], tau_r [N·m]) for one communication step; returns the new state.

        The returned array is a read-only view that the next call overwrites; copy it to keep.
        """
        if self._closed:  # the library is unloaded: calling into it would crash
            raise PlantError("the plant is closed")
        h = self.step_size if dt is None else dt
        self._in_val[0] = tau_u
        self._in_val[1] = tau_r
        c = self._component
        if self.fmi_version == 2:
            status = self._set(c, self._in_vr, 2, self._in_val)
            if status > 1:
                self._check("setReal(tau_u, tau_r)", status)
            status = self._do_step(c, self.time, h, 1)
        else:
            status = self._set(c, self._in_vr, 2, self._in_val, 2)
            if status > 1:
                self._check("setFloat64(tau_u, tau_r)", status)
            status = self._do_step(c, self.time, h, True, *self._flag_refs, self._last_time_ref)
        if status > 1:
            self._after_failed_step(status)
        self.time += h
        status = self._get_outputs()
        if status > 1:
            self._check("getOutputs", status)
        return self._state_view

    def _after_failed_step(self, status: int) -> None:
        if status == 2:
            # the FMU keeps its last good state; report the time it belongs to
            self._get_outputs()
            self.time = self._last_successful_time()
        self._check("doStep", status)

    def _last_successful_time(self) -> float:
        if self.fmi_version == 3:
            return self._last_time.value
        value = ctypes.c_double()
        self._fns["fmi2GetRealStatus"](self._component, 2, ctypes.byref(value))
        return value.value

    @property
    def state(self) -> np.ndarray:
        """Current ``[x, y, psi, u, v, r]`` (read-only view)."""
        return self._state_view

    def get(self, name: str) -> float:
        """Reads any FMU variable by name."""
        self._ensure_open()
        if name not in self.variables:
            raise PlantInputError(f"unknown FMU variable {name!r}")
        self._one_vr[0] = self.variables[name].valueReference
        value = (ctypes.c_double * 1)()
        if self.fmi_version == 2:
            status = self._get(self._component, self._one_vr, 1, value)
        else:
            status = self._get(self._component, self._one_vr, 1, value, 1)
        self._check(f"get({name})", status)
        return value[0]

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._fns["fmi2FreeInstance" if self.fmi_version == 2 else "fmi3FreeInstance"](
                self._component
            )
            self._fmu.freeLibrary()
        finally:
            fmi2_logging.release(self._log_key)
            shutil.rmtree(self._unzip_dir, ignore_errors=True)

    def _ensure_open(self) -> None:
        if self._closed:
            raise PlantError("the plant is closed")

    def __enter__(self) -> Plant:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


def _positive_finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or value <= 0.0:
        raise PlantInputError(f"{name} = {value!r} must be positive and finite")
    return value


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
