"""Where the non-Python parts of cdrloa are: the C sources of the FMUs, the C runtime of the
exported policy and the Modelica package, and where an installed cdrloa caches what it builds.

In a checkout (the package next to ``pyproject.toml`` and ``fmu_build/``) they are the
checkout's own folders, so an edit there takes effect at once. A wheel has no checkout: its
build (``setup.py``) copies the same folders into the package as ``cdrloa/_data/<name>``.

This module imports only the standard library: ``setup.py`` loads it by file path at build
time to learn what to copy, before cdrloa or its dependencies are installed.
"""

from __future__ import annotations

import os
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent.parent  # cdrloa/, this file is in cdrloa/util/
REPO_ROOT = PACKAGE_DIR.parent  # the checkout, when there is one
DATA_DIR = PACKAGE_DIR / "_data"  # the copies in an installed wheel

# resource name -> its folder in a checkout, relative to REPO_ROOT; a wheel has DATA_DIR / name
RESOURCES = {
    "fmu_build": "fmu_build",  # glue/, tools/ and the model folders (vessel, sensors, controller)
    "runtime": "export/runtime",  # the C runtime around a generated policy network
    "modelica": "modelica",  # the Modelica package CDRLOA (the vessel's reference model)
}


def in_checkout() -> bool:
    """True when cdrloa runs from a source checkout (an editable install or PYTHONPATH)."""
    return (REPO_ROOT / "pyproject.toml").is_file() and (REPO_ROOT / "fmu_build").is_dir()


def resource_dir(name: str) -> Path:
    """The folder of resource ``name`` (a key of :data:`RESOURCES`): the checkout's folder when
    running from a checkout, else the wheel's copy. The folder is not checked for existence;
    the code that reads it says what is missing."""
    if name not in RESOURCES:
        raise KeyError(f"no resource {name!r}; known: {sorted(RESOURCES)}")
    return REPO_ROOT / RESOURCES[name] if in_checkout() else DATA_DIR / name


def cache_dir() -> Path:
    """Where an installed cdrloa keeps what it builds (site-packages may be read-only):
    ``$CDRLOA_CACHE_DIR``, else ``$XDG_CACHE_HOME/cdrloa``, else ``~/.cache/cdrloa``."""
    explicit = os.environ.get("CDRLOA_CACHE_DIR")
    if explicit:
        return Path(explicit).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg and Path(xdg).is_absolute() else Path.home() / ".cache"
    return base / "cdrloa"
