"""The vessel as a plant: ``vessel`` (``Plant``, the FMU instance with its fast stepping loop)
and ``model`` (``VesselModel``, the FMU's equations in numpy, for planning).

``from cdrloa.plant import Plant`` works as it always did; the names load on first use, so
importing ``cdrloa.plant.model`` does not load fmpy."""

from __future__ import annotations

_VESSEL = (
    "INPUTS",
    "OUTPUTS",
    "SET_A",
    "STATUS_NAMES",
    "Plant",
    "PlantDiverged",
    "PlantError",
    "PlantInputError",
)
_MODEL = ("VesselModel",)
__all__ = [*_VESSEL, *_MODEL]


def __getattr__(name: str):
    if name in _VESSEL:
        from . import vessel as module
    elif name in _MODEL:
        from . import model as module
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = globals()[name] = getattr(module, name)
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
