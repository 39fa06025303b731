"""Package shadowing (issue 27 item 16): a checkout whose own folder is named ``cdrloa``, with
Python started in its parent, makes ``import cdrloa`` an empty namespace package (the current
folder comes first on ``sys.path`` and holds a folder of that name without ``__init__.py``), so
nothing of the package's top runs and Gymnasium later says "Namespace cdrloa not found". An
editable install still finds the subpackages, so the ones a user reaches first (the CLI, the
environment's entry point, the pytest plugin) call :func:`check_not_shadowed`, which says what
happened instead."""

from __future__ import annotations

import sys
from pathlib import Path

__all__ = ["check_not_shadowed"]


def check_not_shadowed() -> None:
    """``ImportError`` naming the folder if ``cdrloa`` was imported as a namespace package."""
    top = sys.modules.get("cdrloa")
    if top is None or getattr(top, "__file__", None) is not None:
        return
    found = ", ".join(str(p) for p in getattr(top, "__path__", ())) or "a folder"
    package = Path(__file__).resolve().parent.parent
    raise ImportError(
        f"`import cdrloa` found {found}, a folder without __init__.py (a checkout's own "
        f"folder, with Python started in its parent?), not the package {package}: the current "
        "folder comes first on sys.path. Run from inside the checkout or from another folder, "
        "or rename that folder",
        name="cdrloa",
    )
