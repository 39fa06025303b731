"""The exceptions of the FMU layer (``cdrloa.fmi.fmu`` raises them; see its docstring)."""

from __future__ import annotations

from collections.abc import Iterable


class FMUError(RuntimeError):
    """An FMI call failed; ``messages`` holds what the FMU logged for it."""

    def __init__(
        self,
        message: str,
        *,
        function: str = "",
        status: int = 3,
        messages: Iterable[str] = (),
        instance_name: str = "",
    ):
        super().__init__(message)
        self.function = function
        self.status = status
        self.messages = list(messages)
        self.instance_name = instance_name


class FMUFileError(FMUError):
    """The file is not a usable co-simulation FMU for this platform."""


class FMUFileNotFoundError(FMUFileError, FileNotFoundError):
    """There is no file at the given path."""


class FMUUnsupportedError(FMUError, NotImplementedError):
    """The FMU uses something this wrapper does not support (a non-Float64 variable)."""


class FMUInputError(FMUError, ValueError):
    """A value or argument was rejected; the value was not applied."""


class FMUDiverged(FMUError):
    """The integration diverged inside a step (Discard); ``time`` is the last good time."""

    def __init__(self, message: str, *, time: float, **kwargs):
        super().__init__(message, **kwargs)
        self.time = time
