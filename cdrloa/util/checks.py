"""Argument checks, one meaning everywhere: what counts as a number, an integer, positive.

- A *number* is an ``int`` or a ``float`` (numpy's integer and floating scalars included: any
  ``numbers.Real``). A ``bool`` is never a number (``True`` for a step size is a slip, not 1.0),
  and a string is never one, not even ``"0.5"`` (a config value that stayed text).
- An *integer* is an ``int`` (or a numpy integer), never a ``bool`` and never a float, not even
  ``3.0``.
- *finite* rules out NaN and both infinities; ``allow_inf=True`` lets +inf through (a limit
  that may be "none"), never NaN.

Every failure raises ``error`` (``ValueError`` unless the caller has its own subclass, such as
``ScenarioError`` or ``FMUInputError``) with a message that starts with ``NAME = VALUE`` and says
what the value must be, e.g. ``margin = -0.1 must be >= 0``. Each returns the value as a Python
``float`` or ``int``.
"""

from __future__ import annotations

import math
import os
from numbers import Integral, Real
from pathlib import Path

__all__ = ["count", "integer", "non_negative", "number", "output_dir", "output_file", "positive"]


def number(
    name: str,
    value: object,
    *,
    finite: bool = True,
    allow_inf: bool = False,
    error: type[Exception] = ValueError,
) -> float:
    """``value`` as a float. ``finite``: NaN and the infinities are refused (``allow_inf``: +inf
    is let through); ``finite=False`` takes any float, NaN included."""
    if isinstance(value, bool) or not isinstance(value, Real):
        raise error(f"{name} = {_repr(value)} must be a number")
    try:
        result = float(value)
    except OverflowError:  # an int beyond the float range
        raise error(f"{name} = {_repr(value)} must be finite") from None
    if finite and not math.isfinite(result) and not (allow_inf and result == math.inf):
        raise error(f"{name} = {_repr(value)} must be finite{' or +inf' if allow_inf else ''}")
    return result


def positive(
    name: str, value: object, *, allow_inf: bool = False, error: type[Exception] = ValueError
) -> float:
    """A finite number > 0 (or +inf with ``allow_inf``)."""
    result = number(name, value, allow_inf=allow_inf, error=error)
    if not result > 0.0:
        raise error(f"{name} = {_repr(value)} must be positive")
    return result


def non_negative(
    name: str, value: object, *, allow_inf: bool = False, error: type[Exception] = ValueError
) -> float:
    """A finite number >= 0 (or +inf with ``allow_inf``)."""
    result = number(name, value, allow_inf=allow_inf, error=error)
    if not result >= 0.0:
        raise error(f"{name} = {_repr(value)} must be >= 0")
    return result


def integer(
    name: str, value: object, *, minimum: int | None = None, error: type[Exception] = ValueError
) -> int:
    """An integer (>= ``minimum`` if given)."""
    ok = not isinstance(value, bool) and isinstance(value, Integral)
    if not ok or (minimum is not None and value < minimum):
        bound = "" if minimum is None else f" >= {minimum}"
        raise error(f"{name} = {_repr(value)} must be an integer{bound}")
    return int(value)


def count(name: str, value: object, *, error: type[Exception] = ValueError) -> int:
    """An integer >= 1."""
    return integer(name, value, minimum=1, error=error)


def output_dir(name: str, path: str | os.PathLike, *, error: type[Exception] = ValueError) -> Path:
    """``path`` as a folder a command can write its output into, checked before any work: it
    is a directory, or can be made one (its nearest existing ancestor is a directory this
    process may write in). The message names the option and the part of the path at fault,
    e.g. ``--out a/x: a is a file, not a directory``."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise error(f"{name} {path}: exists and is not a directory")
    _writable_ancestor(name, path, path, error)
    return path


def output_file(name: str, path: str | os.PathLike, *, error: type[Exception] = ValueError) -> Path:
    """``path`` as a file a command can write (replace): not a directory, and its folder is one
    or can be made one (as ``output_dir``)."""
    path = Path(path)
    if path.is_dir():
        raise error(f"{name} {path}: is a directory; give the file to write")
    _writable_ancestor(name, path, path.parent, error)
    return path


def _writable_ancestor(name: str, given: Path, folder: Path, error: type[Exception]) -> None:
    ancestor = folder
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise error(f"{name} {given}: {ancestor} is a file, not a directory")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise error(f"{name} {given}: cannot write in {ancestor} (permission denied)")


def _repr(value: object) -> str:
    """``repr(value)``, cut short: a bad value can be a long string or a big array."""
    text = repr(value)
    return text if len(text) <= 80 else text[:60] + "..." + text[-15:]
