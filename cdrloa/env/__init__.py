"""The Gymnasium environment ``cdrloa/VesselAvoid-v0`` and its parts: ``vessel_avoid`` (the env
over the vessel FMU), ``observation`` (sensors, frames, the frame stack and the action table:
pure numpy, shared with the validator), ``reward``, ``mirror`` and ``render``.

``VesselAvoidEnv`` (the entry point ``cdrloa.env:VesselAvoidEnv``) and the observation's names
load on first use, so importing ``cdrloa.env.observation`` loads neither gymnasium nor fmpy."""

from __future__ import annotations

from ..util.shadowing import check_not_shadowed

check_not_shadowed()

_ENV = ("VesselAvoidEnv",)
_OBSERVATION = (
    "ACTIONS",
    "PAPER_FEATURES",
    "RELATIVE_FEATURES",
    "ObservationConfig",
    "ObservationPipeline",
)
__all__ = [*_ENV, *_OBSERVATION]


def __getattr__(name: str):
    if name in _ENV:
        from . import vessel_avoid as module
    elif name in _OBSERVATION:
        from . import observation as module
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = globals()[name] = getattr(module, name)
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
