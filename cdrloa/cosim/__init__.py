"""Co-simulation of the FMU closed loop Vessel.fmu -> Sensors.fmu -> Controller.fmu: our own
master (``master``: Gauss–Seidel or Jacobi), the same loop as an SSP 1.0 file run in libcosim
or fmpy (``ssp``), the Sensors FMU built from the observation (``sensors_fmu``) and the episode
record every closed-loop path yields (``trace``). The names load on first use."""

from __future__ import annotations

_MASTER = ("ORDERS", "ClosedLoopSystem", "Connection", "CosimError")
_SSP = ("SSPError", "read_ssd", "run_ssp_fmpy", "run_ssp_libcosim", "validate_ssd", "write_ssp")
_SENSORS = ("build_sensors_fmu",)
_TRACE = ("EpisodeTrace",)
__all__ = [*_MASTER, *_SSP, *_SENSORS, *_TRACE]


def __getattr__(name: str):
    if name in _MASTER:
        from . import master as module
    elif name in _SSP:
        from . import ssp as module
    elif name in _SENSORS:
        from . import sensors_fmu as module
    elif name in _TRACE:
        from . import trace as module
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = globals()[name] = getattr(module, name)
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
