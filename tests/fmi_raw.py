"""Raw FMI access for conformance tests: every call returns the FMU's status code instead of
raising, and everything the FMU logs is collected in ``messages``."""

from __future__ import annotations

import ctypes
import tempfile
from pathlib import Path

from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
from fmpy.fmi3 import FMU3Slave, fmi3IntermediateUpdateCallback, fmi3LogMessageCallback

from cdrloa.fmi import fmi2_log as fmi2_logging

OK, WARNING, DISCARD, ERROR = 0, 1, 2, 3


def _experiment_args(start_time, tolerance, stop_time) -> tuple:
    """(toleranceDefined, tolerance, startTime, stopTimeDefined, stopTime)"""
    return (
        tolerance is not None,
        0.0 if tolerance is None else tolerance,
        start_time,
        stop_time is not None,
        0.0 if stop_time is None else stop_time,
    )


TIME_VALUE_REFERENCE = 0  # the vessel's, the controller's and the sensors' (their bindings)


class RawFmu:
    """Loads the FMU's library once; instances are created and freed explicitly."""

    def __init__(self, fmu_path: Path, time_value_reference: int = TIME_VALUE_REFERENCE):
        self.md = read_model_description(str(fmu_path))
        self.version = int(self.md.fmiVersion[0])
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        # FMI 2 descriptions leave the independent variable out (describe.c says why); the
        # glue serves it at its value reference all the same
        self.vr.setdefault("time", time_value_reference)
        self._dir = tempfile.TemporaryDirectory(prefix="cdrloa-raw-")
        extract(str(fmu_path), unzipdir=self._dir.name)
        cls = FMU2Slave if self.version == 2 else FMU3Slave
        self.slave = cls(
            guid=self.md.guid,
            unzipDirectory=self._dir.name,
            modelIdentifier=self.md.coSimulation.modelIdentifier,
        )
        self.f = self.slave._functions
        self.messages: list[tuple[int, str]] = []
        self._log_key = None
        if self.version == 2:

            def logger(status, category, message):
                self.messages.append((status, message))

            self._callbacks, self._log_key = fmi2_logging.callbacks_for(logger)
        else:

            def log_message(env, status, category, message):
                self.messages.append((status, message.decode()))

            self._log_message = fmi3LogMessageCallback(log_message)
        self.c = None

    # --- life cycle ---
    def instantiate(self, name: str = "raw", token: str | None = None):
        token = (token if token is not None else self.md.guid).encode()
        if self.version == 2:
            self.c = self.f["fmi2Instantiate"](
                name.encode(), 1, token, b"", ctypes.byref(self._callbacks), 0, 0
            )
        else:
            self.c = self.f["fmi3InstantiateCoSimulation"](
                name.encode(),
                token,
                b"",
                False,
                False,
                False,
                False,
                None,
                0,
                None,
                self._log_message,
                fmi3IntermediateUpdateCallback(),
            )
        return self.c

    def free_instance(self) -> None:
        self.f[f"fmi{self.version}FreeInstance"](self.c)
        self.c = None

    def close(self) -> None:
        self.slave.freeLibrary()
        fmi2_logging.release(self._log_key)
        self._dir.cleanup()

    # --- calls returning the status ---
    def enter_init(
        self,
        start_time: float = 0.0,
        tolerance: float | None = None,
        stop_time: float | None = None,
    ) -> int:
        """FMI 2: fmi2SetupExperiment, then (unless it failed) fmi2EnterInitializationMode;
        FMI 3: fmi3EnterInitializationMode. ``None`` means "not defined"."""
        if self.version == 2:
            status = self.setup_experiment(start_time, tolerance, stop_time)
            return status if status > WARNING else self.f["fmi2EnterInitializationMode"](self.c)
        args = _experiment_args(start_time, tolerance, stop_time)
        return self.f["fmi3EnterInitializationMode"](self.c, *args)

    def setup_experiment(
        self,
        start_time: float = 0.0,
        tolerance: float | None = None,
        stop_time: float | None = None,
    ) -> int:
        """FMI 2 only: fmi2SetupExperiment alone."""
        assert self.version == 2
        return self.f["fmi2SetupExperiment"](
            self.c, *_experiment_args(start_time, tolerance, stop_time)
        )

    def exit_init(self) -> int:
        return self.f[f"fmi{self.version}ExitInitializationMode"](self.c)

    def set(self, values: dict[str, float] | list[tuple[int, float]]) -> int:
        items = [(self.vr[k], v) for k, v in values.items()] if isinstance(values, dict) else values
        n = len(items)
        vrs = (ctypes.c_uint * n)(*(vr for vr, _ in items))
        vals = (ctypes.c_double * n)(*(v for _, v in items))
        if self.version == 2:
            return self.f["fmi2SetReal"](self.c, vrs, n, vals)
        return self.f["fmi3SetFloat64"](self.c, vrs, n, vals, n)

    def get(self, names_or_vrs) -> tuple[int, list[float]]:
        vr_list = [self.vr[x] if isinstance(x, str) else x for x in names_or_vrs]
        n = len(vr_list)
        vrs = (ctypes.c_uint * n)(*vr_list)
        vals = (ctypes.c_double * n)()
        if self.version == 2:
            status = self.f["fmi2GetReal"](self.c, vrs, n, vals)
        else:
            status = self.f["fmi3GetFloat64"](self.c, vrs, n, vals, n)
        return status, list(vals)

    def do_step(self, t: float, h: float) -> int:
        if self.version == 2:
            return self.f["fmi2DoStep"](self.c, t, h, 1)
        self.flags = [ctypes.c_bool() for _ in range(3)]
        self.last_time = ctypes.c_double()
        return self.f["fmi3DoStep"](
            self.c,
            t,
            h,
            True,
            *(ctypes.byref(b) for b in self.flags),
            ctypes.byref(self.last_time),
        )

    def terminated(self) -> bool:
        """FMI 2: fmi2GetBooleanStatus(fmi2Terminated); FMI 3: doStep's terminateSimulation."""
        if self.version == 2:
            value = ctypes.c_int()
            assert self.f["fmi2GetBooleanStatus"](self.c, 3, ctypes.byref(value)) == OK
            return bool(value.value)
        return bool(self.flags[1].value)

    def terminate(self) -> int:
        return self.f[f"fmi{self.version}Terminate"](self.c)

    def reset(self) -> int:
        return self.f[f"fmi{self.version}Reset"](self.c)

    def set_debug_logging(self, on: bool, categories: list[str]) -> int:
        names = (ctypes.c_char_p * len(categories))(*(c.encode() for c in categories))
        return self.f[f"fmi{self.version}SetDebugLogging"](self.c, on, len(categories), names)

    def get_no_integers(self) -> int:
        """Reads zero Integer (FMI 2) / Int32 (FMI 3) variables: only the state check applies."""
        if self.version == 2:
            return self.f["fmi2GetInteger"](self.c, None, 0, None)
        return self.f["fmi3GetInt32"](self.c, None, 0, None, 0)

    def last_message(self) -> str:
        return self.messages[-1][1] if self.messages else ""
