"""Closed-loop validation of an exported controller against the vessel FMU over many scenarios
(``cdrloa validate``): the policy in the loop with the plants (onnxruntime, or the torch policy
of a run for parity: ``policies``, ``closed_loop``, ``lanes``), or the FMU closed loop through
``cdrloa.cosim``; the robustness families and the verdict (``runner``), the metrics with Wilson
intervals (``metrics``), the report and its figures (``report``, ``figures``) and the command
itself (``command``). No torch at import time; ``validate`` loads on first use."""

from __future__ import annotations

_COMMAND = ("ValidationInputError", "ValidationOutcome", "validate")
__all__ = list(_COMMAND)


def __getattr__(name: str):
    if name in _COMMAND:
        from . import command as module
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = globals()[name] = getattr(module, name)
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
