"""One process-wide FMI 2 logger that routes messages to the instance they belong to.

FMI 2 loggers are variadic, which ctypes cannot receive; fmpy formats them in a native proxy
(``addLoggerProxy``) that forwards to a single *global* Python callback — the last one
registered. Giving every instance its own callback therefore sends all messages to the newest
instance, and into freed memory once that one is gone. Instead, every instance created here
shares one callback that lives as long as the process and dispatches on the
``componentEnvironment`` key; messages of instances we did not create (fmpy's defaults) still
go to fmpy's printer."""

from __future__ import annotations

import ctypes
import itertools
from collections.abc import Callable

from fmpy import calloc, free
from fmpy.fmi1 import printLogMessage
from fmpy.fmi2 import (
    addLoggerProxy,
    fmi2CallbackAllocateMemoryTYPE,
    fmi2CallbackFreeMemoryTYPE,
    fmi2CallbackFunctions,
    fmi2CallbackLoggerTYPE,
)

Target = Callable[[int, str, str], None]  # (status, category, message)

_targets: dict[int, Target] = {}
_keys = itertools.count(1)


def _dispatch(env, instance_name, status, category, message) -> None:
    target = _targets.get(env or 0)
    if target is None:
        printLogMessage(env, instance_name, status, category, message)
        return
    target(status, category.decode(errors="replace"), message.decode(errors="replace"))


_LOGGER = fmi2CallbackLoggerTYPE(_dispatch)  # module-level: never freed while the FMU may call


def callbacks_for(target: Target) -> tuple[fmi2CallbackFunctions, int]:
    """FMI 2 callback functions whose log messages reach ``target``; keep the struct alive
    while the instance lives and pass the key to ``release`` after freeing it."""
    key = next(_keys)
    _targets[key] = target
    callbacks = fmi2CallbackFunctions()
    callbacks.logger = _LOGGER
    callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
    callbacks.componentEnvironment = ctypes.c_void_p(key)
    addLoggerProxy(ctypes.byref(callbacks))
    return callbacks, key


def release(key: int) -> None:
    _targets.pop(key, None)
