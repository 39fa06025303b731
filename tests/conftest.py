"""Shared fixtures: the vessel FMUs, built once per test session from this checkout.

CDRLOA_TEST_FMU2 / CDRLOA_TEST_FMU3 point the suite at prebuilt FMUs instead (the sanitizer
test uses this to rerun the error-contract tests against an ASan/UBSan build).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from cdrloa.fmu_builder import BuildOptions, build_fmu


def _fmu(tmp_path_factory, version: int) -> Path:
    prebuilt = os.environ.get(f"CDRLOA_TEST_FMU{version}")
    if prebuilt:
        return Path(prebuilt)
    out = tmp_path_factory.mktemp(f"fmi{version}") / "Vessel.fmu"
    return build_fmu(out, BuildOptions(fmi_version=version))


@pytest.fixture(scope="session")
def vessel_fmu(tmp_path_factory) -> Path:
    """FMI 2.0 co-simulation vessel FMU."""
    return _fmu(tmp_path_factory, 2)


@pytest.fixture(scope="session")
def vessel_fmu3(tmp_path_factory) -> Path:
    """FMI 3.0 co-simulation vessel FMU."""
    return _fmu(tmp_path_factory, 3)


@pytest.fixture(scope="session", params=[2, 3], ids=["fmi2", "fmi3"])
def any_fmu(request, vessel_fmu, vessel_fmu3) -> Path:
    """Each FMI version in turn."""
    return vessel_fmu if request.param == 2 else vessel_fmu3
