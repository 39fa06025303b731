"""FMI conformance of the vessel FMU: validation, exported API, model description contract,
and a rebuild from the FMU's own sources/."""

from __future__ import annotations

import ctypes
import re
import zipfile
from pathlib import Path

import fmpy
import numpy as np
import pytest
from fmpy import read_model_description, simulate_fmu
from fmpy.validation import validate_fmu
from fmu_rebuild import rebuild_from_sources

from cdrloa.fmi.builder import fmi_header_dir

OUTPUT_UNITS = {"x": "m", "y": "m", "psi": "rad", "u": "m/s", "v": "m/s", "r": "rad/s"}
SET_B = {
    "m": 23.8,
    "Iz": 1.76,
    "xg": 0.046,
    "X_udot": -2.0,
    "Y_vdot": -10.0,
    "Y_rdot": 0.0,
    "N_vdot": 0.0,
    "N_rdot": -1.0,
    "X_u": -0.7225,
    "X_absu_u": -1.3274,
    "X_uuu": -5.8664,
    "Y_v": -0.8612,
    "Y_absv_v": -36.2823,
    "Y_absr_v": -0.805,
    "Y_r": 0.1079,
    "Y_absv_r": -0.845,
    "Y_absr_r": -3.45,
    "N_v": 0.1052,
    "N_absv_v": 5.0437,
    "N_absr_v": 0.13,
    "N_r": -1.9,
    "N_absv_r": 0.08,
    "N_absr_r": -0.75,
}


def test_validate_fmu_reports_no_problems(any_fmu):
    assert validate_fmu(str(any_fmu)) == []


def declared_functions(version: int) -> list[str]:
    """Every function the official FMI header declares."""
    text = (fmi_header_dir() / f"fmi{version}Functions.h").read_text()
    return sorted(set(re.findall(rf"#define (fmi{version}\w+)\s+fmi{version}FullName", text)))


def test_all_fmi_functions_are_exported(any_fmu, tmp_path):
    md = read_model_description(str(any_fmu))
    version = int(md.fmiVersion[0])
    platform = fmpy.platform if version == 2 else fmpy.platform_tuple
    with zipfile.ZipFile(any_fmu) as z:
        z.extractall(tmp_path)
    lib = ctypes.CDLL(str(tmp_path / "binaries" / platform / "Vessel.so"))
    names = declared_functions(version)
    assert len(names) == (44 if version == 2 else 75)
    missing = [n for n in names if not hasattr(lib, n)]
    assert missing == []


def test_model_description_contract(any_fmu):
    md = read_model_description(str(any_fmu))
    variables = {v.name: v for v in md.modelVariables}
    for name, unit in OUTPUT_UNITS.items():
        v = variables[name]
        assert (v.causality, v.initial, v.unit) == ("output", "exact", unit)
        assert float(v.start) == 0.0
    assert variables["u"].max is not None and variables["x"].min is not None
    for name, unit in (("tau_u", "N"), ("tau_r", "N.m")):
        v = variables[name]
        assert (v.causality, v.unit) == ("input", unit)
        assert float(v.min) < 0 < float(v.max)
    gain = variables["disturbance_gain"]
    assert (gain.causality, gain.variability, float(gain.start)) == ("parameter", "fixed", 1.0)
    for name, value in SET_B.items():
        assert variables[name].causality == "parameter"
        assert float(variables[name].start) == value, name
        assert variables[name].unit, f"{name} has no unit"
    units = {u.name for u in md.unitDefinitions}
    assert {v.unit for v in md.modelVariables if v.unit} <= units
    assert (md.defaultExperiment.stopTime, md.defaultExperiment.stepSize) == ("25", "0.1")


def test_fmu_ships_its_sources(any_fmu):
    md = read_model_description(str(any_fmu))
    files = md.buildConfigurations[0].sourceFileSets[0].sourceFiles
    assert "vessel.c" in files and "glue.c" in files
    with zipfile.ZipFile(any_fmu) as z:
        shipped = {n.removeprefix("sources/") for n in z.namelist() if n.startswith("sources/")}
    assert set(files) <= shipped
    assert {"vessel.h", "glue.h", "model_interface.h"} <= shipped


def simulate(fmu: Path, **start) -> np.ndarray:
    result = simulate_fmu(
        str(fmu),
        stop_time=20.0,
        output_interval=0.1,
        start_values={"tau_u": 12.0, "tau_r": 1.5, **start},
    )
    return np.column_stack([result[n] for n in ("time", *OUTPUT_UNITS)])


def test_rebuild_from_sources_gives_identical_results(any_fmu, tmp_path):
    rebuilt = rebuild_from_sources(any_fmu, tmp_path)
    assert validate_fmu(str(rebuilt)) == []
    original = simulate(any_fmu)
    assert np.abs(original[-1, 1:]).max() > 1.0  # the vessel actually moved
    np.testing.assert_array_equal(simulate(rebuilt), original)


def test_fmpy_simulate_uses_start_values_as_initial_state(any_fmu):
    trajectory = simulate(any_fmu, x=3.0, psi=0.5, disturbance_gain=0.0)
    assert trajectory[0, 1] == 3.0 and trajectory[0, 3] == 0.5
    assert trajectory[-1, 0] == pytest.approx(20.0)
