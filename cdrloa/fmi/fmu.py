"""A generic FMI 2.0 / 3.0 co-simulation FMU: validate, extract and instantiate once, then
``reset()`` and step as often as needed.

    with FMU("Controller.fmu", instance_name="controller") as fmu:
        sensors, commands = fmu.port(["x", "y", "psi"]), fmu.port(["tau_u", "tau_r"])
        fmu.reset({"x": 1.0})
        sensors.values[:] = (1.0, 2.0, 0.3)
        fmu.set(sensors)
        fmu.do_step(0.1)
        tau_u, tau_r = fmu.get(commands)

Hot path. ``port(names)`` allocates the value-reference and value arrays once; ``set``, ``get``
and ``do_step`` pass them to the FMI functions fmpy already loaded (its ctypes handles), so a
step allocates nothing. ``get`` returns a read-only view of the port's values that the next
``get`` of that port overwrites; copy it to keep it. Only Float64 (FMI 3) / Real (FMI 2)
variables are supported; other types raise ``FMUUnsupportedError``.

Errors. Every failed FMI call raises, carrying what the FMU logged for it:

- ``FMUError`` (a ``RuntimeError``): any failed call (wrong call sequence, invalid parameter
  set, Fatal) and use after ``close()``. ``FMUFileError``: the file is not a usable FMU
  (missing, not a zip, no modelDescription.xml, no co-simulation, no binary for this platform).
- ``FMUInputError`` (also a ``ValueError``): a rejected value or argument (unknown variable,
  not a number, out of range, bad step size); the value was not applied and the instance can
  go on. The FMU's own rejections are recognised by the phrases of this project's glue code
  (fmu_build/glue/glue.c); other FMUs' rejections are plain ``FMUError``.
- ``FMUDiverged``: ``doStep`` returned Discard; ``time`` is the last successful time. The
  instance keeps its last good state until the next ``reset()``.

``reset()`` keeps the parameters of the last good reset when it fails and leaves the instance
freshly instantiated: call ``reset()`` again before stepping.

Logging. FMI 2 messages go through the process-wide router in ``fmi2_log`` (fmpy's FMI 2
logger proxy has a single global target), FMI 3 messages through the instance's own
logMessage callback. Either way they reach the Python logger ``logger_name`` (Warning status
at WARNING, the rest at DEBUG: errors also arrive as exceptions) and are kept, per instance,
for the exception of the failing call.

Extraction. An FMU file is extracted once per process and its library loaded once; the
instances of one file share them (``cdrloa.fmi.extraction``), each with instance memory of its
own. The last instance to ``close()`` (also called by ``__del__`` and the context manager)
removes the extracted files. ``remove_stale_extractions`` (there) removes what processes that
died without closing left behind.
"""

from __future__ import annotations

import collections
import ctypes
import logging
import math
import os
import zipfile
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np
from fmpy import platform, platform_tuple, read_model_description, sharedLibraryExtension

from ..util import checks
from . import extraction, fmi2_log
from .errors import (
    FMUDiverged,
    FMUError,
    FMUFileError,
    FMUFileNotFoundError,
    FMUInputError,
    FMUUnsupportedError,
)

STATUS_NAMES = ("OK", "Warning", "Discard", "Error", "Fatal", "Pending")
FLOAT_TYPES = ("Real", "Float64")  # the FMI 2 and FMI 3 names of a double
# how the glue's messages say that a value or argument was rejected (fmu_build/glue/glue.c)
_REJECTION_PHRASES = (
    "is not a finite number",
    "is out of range",
    "unknown value reference",
    "communicationStepSize =",
)
_FMI2_LAST_SUCCESSFUL_TIME = 2  # fmi2StatusKind
_STALE = object()  # marks a cache to rebuild


class Port:
    """Preallocated arrays for one fixed list of Float64 variables of one FMU instance.

    ``values`` is a writable float64 view over ``buffer`` (a ctypes double array; writing a
    scalar into ``buffer[i]`` is the cheapest way in); ``view`` is the read-only view that
    ``FMU.get`` returns. Make ports with ``FMU.port``.
    """

    __slots__ = ("names", "size", "buffer", "values", "view", "_refs", "_args", "_token")

    def __init__(
        self, names: tuple[str, ...], refs: Iterable[int], component, fmi3: bool, token: object
    ):
        n = len(names)
        self.names = names
        self.size = n
        self._refs = (ctypes.c_uint * n)(*refs)
        self.buffer = (ctypes.c_double * n)()
        self.values = np.ctypeslib.as_array(self.buffer)
        self.view = self.values.view()
        self.view.flags.writeable = False
        # the argument lists of fmi2SetReal/GetReal, or of fmi3Set/GetFloat64 (+ nValues)
        self._args = (component, self._refs, n, self.buffer, *((n,) if fmi3 else ()))
        self._token = token  # the owner's while it is open

    def __repr__(self) -> str:
        return f"Port({list(self.names)})"


class _Log:
    """Forwards one instance's messages to a Python logger and keeps the recent ones for the
    exception of a failing call (bounded, so an FMU that warns every step cannot grow it)."""

    def __init__(self, logger: logging.Logger, instance_name: str):
        self.logger = logger
        self.instance_name = instance_name
        self.pending: collections.deque[tuple[int, str]] = collections.deque(maxlen=32)

    def add(self, status: int, category: str, message: str) -> None:
        self.pending.append((status, message))
        # errors also reach the caller as exceptions, so only warnings are worth a log line
        level = logging.WARNING if status == 1 else logging.DEBUG
        self.logger.log(level, "[%s] %s: %s", self.instance_name, category, message)

    def take(self) -> list[str]:
        """The reasons of the call that just failed: what was logged as Discard or worse (every
        failure takes them, so they are this call's), else everything recent."""
        reasons = [m for status, m in self.pending if status >= 2] or [m for _, m in self.pending]
        self.pending.clear()
        return reasons


class FMU:
    """One instance of a co-simulation FMU (FMI 2.0 or 3.0), extracted and instantiated once.

    ``parameters`` are stored overrides applied at every ``reset()`` (see ``set_parameters``).
    Call ``reset()`` before the first ``do_step()``.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        instance_name: str = "fmu",
        parameters: Mapping[str, float] | None = None,
        logger_name: str = "cdrloa.fmu",
    ):
        # what close() and __del__ look at, valid even if construction fails
        self._slave = None
        # ports carry the token of the open instance; close() replaces it by one no port has
        self._token = object()
        self._ready = False  # initialised and open: do_step may call into the library
        self._extraction: extraction.Extraction | None = None
        self._log_key: int | None = None

        self.path = Path(path)
        self.instance_name = instance_name
        key, shared = extraction.find(self.path)
        # shared by the instances of one file (read it, do not change it)
        self.model_description = md = (
            shared.model_description if shared is not None else _read_model_description(self.path)
        )
        self.fmi_version = int(md.fmiVersion.split(".")[0])
        self.variables = {v.name: v for v in md.modelVariables}
        self.parameter_names = tuple(
            v.name for v in md.modelVariables if v.causality == "parameter"
        )
        default = md.defaultExperiment
        step = default.stepSize if default is not None else None
        self._step_size: float | None = None if step is None else float(step)
        self._time = 0.0
        # both dicts are replaced, never changed in place, so they can be shared
        self._parameters: dict[str, float] = {}
        self._parameter_args: object = _STALE  # the fmiSet arguments for them, built once
        self.set_parameters(parameters or {})
        self._good_parameters = self._parameters  # those of the last successful reset
        self._log = _Log(logging.getLogger(logger_name), instance_name)

        self._extraction = extraction.acquire(self.path, key, md)
        try:
            self._instantiate()
        except BaseException:
            files, self._extraction = self._extraction, None
            extraction.release(files)
            raise
        self._bind_functions()
        self._first_reset = True

    # --- set-up ---------------------------------------------------------------------------

    def _instantiate(self) -> None:
        md = self.model_description
        files = self._extraction
        cls = extraction.SharedFMU2Slave if self.fmi_version == 2 else extraction.SharedFMU3Slave
        # fmpy changes into the library's folder while it loads it and back (without finally):
        # the working directory is the process's, so one thread at a time, and it is restored
        with extraction.LOAD_LOCK:
            cwd = os.getcwd()
            try:
                slave = cls(
                    guid=md.guid,
                    unzipDirectory=str(files.directory),
                    modelIdentifier=md.coSimulation.modelIdentifier,
                    instanceName=self.instance_name,
                    functions=files.functions,
                )
            except Exception as exc:  # a library that does not load or lacks FMI functions
                raise FMUFileError(f"{self.path}: cannot load its binary: {exc}") from None
            finally:
                os.chdir(cwd)
        if files.functions is None:
            files.keep_library(slave)
        log = self._log
        try:
            if self.fmi_version == 2:
                callbacks, self._log_key = fmi2_log.callbacks_for(log.add)
                self._callbacks = callbacks  # must outlive the instance
                slave.instantiate(callbacks=callbacks)
            else:

                def log_message(env, status, category, message):
                    category = (category or b"").decode(errors="replace")
                    log.add(status, category, (message or b"").decode(errors="replace"))

                slave.instantiate(logMessage=log_message)  # fmpy keeps the callback alive
        except Exception as exc:  # fmpy raises a bare Exception on a NULL instance
            slave.freeLibrary()
            fmi2_log.release(self._log_key)
            self._log_key = None
            raise FMUError(
                f"could not instantiate {self.path}: {'; '.join(log.take()) or exc}",
                function="instantiate",
                instance_name=self.instance_name,
            ) from None
        self._slave = slave

    def _bind_functions(self) -> None:
        f = self._slave._functions
        self._functions = f
        self._component = self._slave.component
        self._fmi3 = self.fmi_version == 3
        p = "fmi3" if self._fmi3 else "fmi2"
        self._set_fn = f["fmi3SetFloat64" if self._fmi3 else "fmi2SetReal"]
        self._get_fn = f["fmi3GetFloat64" if self._fmi3 else "fmi2GetReal"]
        self._set_name = "setFloat64" if self._fmi3 else "setReal"
        self._get_name = "getFloat64" if self._fmi3 else "getReal"
        self._do_step_fn = f[f"{p}DoStep"]
        self._reset_fn = f[f"{p}Reset"]
        if self._fmi3:  # fmi3DoStep's out-arguments, allocated once
            self._last_time = ctypes.c_double()
            self._step_outs = (
                *(ctypes.byref(ctypes.c_bool()) for _ in range(3)),  # eventHandlingNeeded,
                ctypes.byref(self._last_time),  # terminateSimulation, earlyReturn, lastTime
            )

    # --- properties -----------------------------------------------------------------------

    @property
    def time(self) -> float:
        """The current communication point (moved by ``reset`` and ``do_step``)."""
        return self._time

    @property
    def step_size(self) -> float | None:
        """What ``do_step()`` advances by when given no ``h`` (DefaultExperiment's stepSize
        unless set; None if the FMU has none)."""
        return self._step_size

    @step_size.setter
    def step_size(self, value: float | None) -> None:
        self._step_size = None if value is None else _positive("step_size", value)

    @property
    def closed(self) -> bool:
        return self._slave is None

    @property
    def parameters(self) -> dict[str, float]:
        """The parameter overrides applied at every reset (FMU defaults for the rest)."""
        return dict(self._parameters)

    def set_parameters(self, parameters: Mapping[str, float]) -> None:
        """Stores parameter overrides, checked against the model description's ranges; they
        take effect at the next ``reset()``."""
        not_params = [n for n in parameters if n not in self.parameter_names]
        if not_params:
            raise FMUInputError(
                f"{not_params} are not FMU parameters; parameters are {list(self.parameter_names)}"
            )
        checked = {k: self._checked_parameter(k, v) for k, v in parameters.items()}
        if checked:
            self._use_parameters({**self._parameters, **checked})

    def _use_parameters(self, parameters: dict[str, float]) -> None:
        if parameters is not self._parameters:
            self._parameters = parameters
            self._parameter_args = _STALE

    def _checked_parameter(self, name: str, value) -> float:
        var = self._float_variable(name)
        number = _number(name, value)  # NaN passes here: it is named below
        lo = float(var.min) if var.min is not None else -math.inf
        hi = float(var.max) if var.max is not None else math.inf
        if not math.isfinite(number):
            raise FMUInputError(f"{name} = {number} is not a finite number")
        if not lo <= number <= hi:
            raise FMUInputError(f"{name} = {number:g} is out of range [{lo:g}, {hi:g}]")
        return number

    # --- status handling ------------------------------------------------------------------

    def _check(self, function: str, status: int) -> None:
        if status > 1:  # OK or Warning (already logged) pass
            self._raise(function, status)

    def _raise(self, function: str, status: int):
        messages = self._log.take()
        name = STATUS_NAMES[status] if 0 <= status < len(STATUS_NAMES) else str(status)
        text = f"{function} returned {name}: " + ("; ".join(messages) or "the FMU logged no reason")
        details = dict(
            function=function, status=status, messages=messages, instance_name=self.instance_name
        )
        if status == 2:
            raise FMUDiverged(text, time=self._time, **details)
        rejected = any(phrase in text for phrase in _REJECTION_PHRASES)
        raise (FMUInputError if rejected else FMUError)(text, **details)

    def _ensure_open(self) -> None:
        if self._slave is None:
            raise FMUError(
                f"FMU instance {self.instance_name!r} ({self.path.name}) is closed",
                instance_name=self.instance_name,
            )

    def _float_variable(self, name: str):
        var = self.variables.get(name)
        if var is None:
            raise FMUInputError(
                f"unknown FMU variable {name!r}; known: {sorted(self.variables)}",
                instance_name=self.instance_name,
            )
        if var.type not in FLOAT_TYPES:
            raise FMUUnsupportedError(
                f"{name} is a {var.type} variable; only Float64/Real variables are supported",
                instance_name=self.instance_name,
            )
        return var

    # --- initialisation -------------------------------------------------------------------

    def reset(self, start_values: Mapping[str, float] | None = None, start_time: float = 0.0):
        """Starts a new simulation at ``start_time``: on the first call initialises the fresh
        instance, later calls do fmiReset first; then applies the stored parameters and
        ``start_values``, enters and exits initialisation mode.

        On failure the parameters of the last good reset are restored and the instance is left
        freshly instantiated (call ``reset()`` again before stepping); a call rejected before
        reaching the FMU (closed, unknown name, not a number) leaves the simulation as it was.
        """
        try:
            self._ensure_open()
            start = (
                self._set_args(self._references_and_values(start_values)) if start_values else None
            )
            t0 = _number("start_time", start_time)
            if not math.isfinite(t0):
                raise FMUInputError(f"start_time = {t0} is not a finite number")
        except FMUError:
            self._use_parameters(self._good_parameters)
            raise
        self._ready = False
        self._log.pending.clear()  # what earlier calls logged is no reason for this one's failure
        c = self._component
        try:
            if not self._first_reset:
                self._check("reset", self._reset_fn(c))
            self._first_reset = False
            self._time = t0
            if self._parameter_args is _STALE:
                self._parameter_args = self._set_args(self._references_and_values(self._parameters))
            self._call_set(self._parameter_args, "reset: parameters")
            self._call_set(start, "reset: start values")
            self._initialise(t0)
        except FMUError:
            # keep the parameters that worked; the FMU goes back to a clean instantiated state
            self._use_parameters(self._good_parameters)
            self._reset_fn(c)
            self._log.pending.clear()
            raise
        self._good_parameters = self._parameters
        self._ready = True

    def _initialise(self, start_time: float) -> None:
        f, c = self._functions, self._component
        if self._fmi3:
            status = f["fmi3EnterInitializationMode"](c, False, 0.0, start_time, False, 0.0)
            self._check("enterInitializationMode", status)
            self._check("exitInitializationMode", f["fmi3ExitInitializationMode"](c))
        else:
            status = f["fmi2SetupExperiment"](c, 0, 0.0, start_time, 0, 0.0)
            self._check("setupExperiment", status)
            self._check("enterInitializationMode", f["fmi2EnterInitializationMode"](c))
            self._check("exitInitializationMode", f["fmi2ExitInitializationMode"](c))

    # --- hot path -------------------------------------------------------------------------

    def port(self, names: Iterable[str]) -> Port:
        """Preallocated arrays for reading or writing ``names`` (Float64 variables)."""
        self._ensure_open()
        names = (names,) if isinstance(names, str) else tuple(names)
        if not names:
            raise FMUInputError("a port needs at least one variable name")
        refs = [self._float_variable(n).valueReference for n in names]
        return Port(names, refs, self._component, self._fmi3, self._token)

    def set(self, port: Port) -> None:
        """Writes ``port.values`` to the FMU."""
        if port._token is not self._token:
            self._foreign_port(port)
        status = self._set_fn(*port._args)
        if status > 1:
            self._raise(f"{self._set_name}({', '.join(port.names)})", status)

    def get(self, port: Port) -> np.ndarray:
        """Reads the port's variables; returns ``port.view`` (read-only, overwritten by the
        next ``get`` of this port)."""
        if port._token is not self._token:
            self._foreign_port(port)
        status = self._get_fn(*port._args)
        if status > 1:
            self._raise(f"{self._get_name}({', '.join(port.names)})", status)
        return port.view

    def do_step(self, h: float | None = None) -> None:
        """Advances ``time`` by ``h`` (default ``step_size``)."""
        if not self._ready:
            self._not_ready()
        if h is None:
            h = self._step_size
            if h is None:
                raise FMUInputError(f"{self.path.name} has no default step size; pass h")
        else:
            try:
                valid = 0.0 < h < math.inf  # also False for NaN
            except TypeError:
                valid = False
            if not valid:
                raise FMUInputError(
                    f"doStep: communicationStepSize = {h!r} must be positive and finite",
                    function="doStep",
                    instance_name=self.instance_name,
                )
        if self._fmi3:
            status = self._do_step_fn(self._component, self._time, h, True, *self._step_outs)
        else:
            status = self._do_step_fn(self._component, self._time, h, 1)
        if status > 1:
            self._step_failed(status)
        self._time += h

    def _step_failed(self, status: int) -> None:
        if status == 2:  # the FMU stopped at its last good state; report the time of that
            self._time = self._last_successful_time()
        self._raise("doStep", status)

    def _last_successful_time(self) -> float:
        if self._fmi3:
            return self._last_time.value
        value = ctypes.c_double(self._time)
        status = self._functions["fmi2GetRealStatus"](
            self._component, _FMI2_LAST_SUCCESSFUL_TIME, ctypes.byref(value)
        )
        return value.value if status <= 1 else self._time

    def _foreign_port(self, port: Port):
        self._ensure_open()
        raise FMUInputError(
            f"{port!r} belongs to another FMU instance than {self.instance_name!r}",
            instance_name=self.instance_name,
        )

    def _not_ready(self):
        self._ensure_open()
        raise FMUError(
            f"FMU instance {self.instance_name!r} is not initialised; call reset() first",
            function="doStep",
            instance_name=self.instance_name,
        )

    # --- convenience (allocates) ----------------------------------------------------------

    def get_value(self, name: str) -> float:
        """Reads one Float64 variable by name."""
        self._ensure_open()
        port = self.port((name,))
        return float(self.get(port)[0])

    def set_values(self, values: Mapping[str, float]) -> None:
        """Writes Float64 variables by name in one call (this project's FMUs then apply all
        of them or, rejecting one, none)."""
        self._ensure_open()
        self._call_set(self._set_args(self._references_and_values(values)), self._set_name)

    def _references_and_values(self, values: Mapping[str, float]) -> tuple[list[int], list]:
        refs = [self._float_variable(name).valueReference for name in values]
        return refs, [_number(name, value) for name, value in values.items()]

    def _set_args(self, refs_and_values: tuple[list[int], list[float]]) -> tuple | None:
        """The arguments of fmi2SetReal / fmi3SetFloat64 for these values (None if empty)."""
        refs, values = refs_and_values
        n = len(refs)
        if n == 0:
            return None
        vr, buffer = (ctypes.c_uint * n)(*refs), (ctypes.c_double * n)(*values)
        return (self._component, vr, n, buffer, *((n,) if self._fmi3 else ()))

    def _call_set(self, args: tuple | None, function: str) -> None:
        if args is not None:
            self._check(function, self._set_fn(*args))

    # --- life cycle -----------------------------------------------------------------------

    def close(self) -> None:
        """Frees the instance, unloads the library and removes the extracted files."""
        slave, self._slave = self._slave, None
        if slave is None:
            return
        self._ready = False
        self._token = object()  # ports of this instance now fail their check, not crash
        try:
            self._functions["fmi3FreeInstance" if self._fmi3 else "fmi2FreeInstance"](
                self._component
            )
            slave.freeLibrary()
        finally:
            fmi2_log.release(self._log_key)
            self._log_key = None
            files, self._extraction = self._extraction, None
            extraction.release(files)

    def __enter__(self) -> FMU:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    def __repr__(self) -> str:
        state = "closed" if self.closed else f"t={self._time:g}"
        return f"<FMU {self.instance_name!r} {self.path.name} FMI {self.fmi_version}, {state}>"


# --- file checks --------------------------------------------------------------------------


def _read_model_description(path: Path):
    """The model description, after checking that ``path`` is a co-simulation FMU with a binary
    for this platform; every problem is an FMUFileError naming the path."""
    if not path.exists():
        raise FMUFileNotFoundError(f"no FMU at {path}")
    if not path.is_file():
        raise FMUFileError(f"{path} is not a file (an FMU is a zip archive)")
    try:
        with zipfile.ZipFile(path) as archive:
            members = set(archive.namelist())
    except (zipfile.BadZipFile, OSError) as exc:
        raise FMUFileError(f"{path} is not an FMU: not a readable zip archive ({exc})") from None
    if "modelDescription.xml" not in members:
        raise FMUFileError(f"{path} is not an FMU: it has no modelDescription.xml")
    try:
        md = read_model_description(str(path))
    except Exception as exc:  # fmpy raises bare Exceptions, lxml errors and ValidationError
        raise FMUFileError(f"{path}: invalid modelDescription.xml: {exc}") from None
    major = md.fmiVersion.split(".")[0]
    if major not in ("2", "3"):
        raise FMUUnsupportedError(f"{path} is an FMI {md.fmiVersion} FMU; only 2.0 and 3.0 work")
    if md.coSimulation is None:
        raise FMUFileError(f"{path} has no co-simulation interface (model exchange only)")
    folder = platform_tuple if major == "3" else platform
    binary = f"binaries/{folder}/{md.coSimulation.modelIdentifier}{sharedLibraryExtension}"
    if binary not in members:
        found = sorted({m.split("/")[1] for m in members if m.startswith("binaries/")} - {""})
        raise FMUFileError(
            f"{path} has no binary for this platform: {binary} is missing"
            + (f" (it has binaries for {', '.join(found)})" if found else " (it has none)")
        )
    return md


# --- argument checks (cdrloa.util.checks, raising FMUInputError) ----------------------------


def _number(name: str, value) -> float:
    """Any float, NaN and the infinities included: the FMU itself refuses what it cannot take."""
    return checks.number(name, value, finite=False, error=FMUInputError)


def _positive(name: str, value) -> float:
    return checks.positive(name, value, error=FMUInputError)
