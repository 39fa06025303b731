"""The FMU builder and glue carry models other than the vessel: a test-only gain model
(``tests/data/fmu_models/gain/``, y = k * u) whose law, like a controller's generated network,
lives in a separate directory given at build time."""

from __future__ import annotations

import ctypes
import dataclasses
import math
import os
import shutil
import zipfile
from pathlib import Path

import fmpy
import numpy as np
import pytest
from fmi_raw import ERROR, OK, RawFmu
from fmpy import read_model_description, simulate_fmu
from fmpy.build import build_platform_binary
from fmpy.validation import validate_fmu
from lxml import etree

from cdrloa.fmi.builder import BuildError, BuildOptions, ModelSpec, build_fmu

GAIN_DIR = Path(__file__).parent / "data" / "fmu_models" / "gain"
LAW_C = '#include "gain.h"\n\ndouble gain_law(double k, double u) { return k * u; }\n'
GAIN = ModelSpec(
    identifier="Gain",
    sources=("gain_binding.c", "gain_law.c"),
    headers=("gain.h",),
    folder=GAIN_DIR,
)


GAIN_TIME_VR = 3  # the test model's variable table puts time last


@pytest.fixture(scope="module")
def generated_dir(tmp_path_factory) -> Path:
    """Stands in for an export directory of generated C, outside fmu_build/."""
    path = tmp_path_factory.mktemp("generated")
    (path / "gain_law.c").write_text(LAW_C)
    return path


@pytest.fixture(scope="module")
def gain_spec(generated_dir) -> ModelSpec:
    return dataclasses.replace(GAIN, extra_dirs=(generated_dir,))


@pytest.fixture(scope="module", params=[2, 3], ids=["fmi2", "fmi3"])
def gain_fmu(request, gain_spec, tmp_path_factory) -> Path:
    """CDRLOA_TEST_GAIN_FMU2 / 3 point at prebuilt FMUs instead (the sanitizer test's)."""
    prebuilt = os.environ.get(f"CDRLOA_TEST_GAIN_FMU{request.param}")
    if prebuilt:
        return Path(prebuilt)
    out = tmp_path_factory.mktemp(f"gain{request.param}")
    return build_fmu(out / gain_spec.default_output, BuildOptions(request.param), gain_spec)


@pytest.fixture
def raw(gain_fmu):
    fmu = RawFmu(gain_fmu, time_value_reference=GAIN_TIME_VR)
    assert fmu.instantiate()
    yield fmu
    fmu.free_instance()
    fmu.close()


def test_gain_fmu_validates_and_ships_its_sources(gain_fmu):
    assert gain_fmu.name == "Gain.fmu"
    assert validate_fmu(str(gain_fmu)) == []
    md = read_model_description(str(gain_fmu))
    assert md.coSimulation.modelIdentifier == "Gain"
    version = int(md.fmiVersion[0])
    with zipfile.ZipFile(gain_fmu) as z:
        names = set(z.namelist())
    platform = fmpy.platform if version == 2 else fmpy.platform_tuple
    assert f"binaries/{platform}/Gain{fmpy.sharedLibraryExtension}" in names
    shipped = {n.removeprefix("sources/") for n in names if n.startswith("sources/")}
    expected = {"glue.c", f"fmi{version}Functions.c", "gain_binding.c", "gain_law.c"}
    assert expected | {"gain.h", "glue.h", "model_interface.h"} <= shipped
    assert "vessel.c" not in shipped
    assert set(md.buildConfigurations[0].sourceFileSets[0].sourceFiles) == expected


def test_model_description_follows_the_variable_table(gain_fmu):
    md = read_model_description(str(gain_fmu))
    variables = {v.name: v for v in md.modelVariables}
    fmi3 = md.fmiVersion.startswith("3")
    # FMI 2 descriptions leave the optional independent variable out (fmu_build/tools/describe.c)
    assert {n: v.valueReference for n, v in variables.items()} == {
        "u": 0,
        "y": 1,
        "k": 2,
        **({"time": GAIN_TIME_VR} if fmi3 else {}),
    }
    y = variables["y"]
    assert (y.causality, y.initial, y.start) == ("output", "calculated", None)
    assert [u.variable.name for u in md.initialUnknowns] == ["y"]
    assert [o.variable.name for o in md.outputs] == ["y"]
    assert (variables["k"].causality, variables["k"].initial) == ("parameter", "exact")
    assert float(variables["k"].start) == 2.0
    assert not fmi3 or variables["time"].causality == "independent"
    assert md.defaultExperiment.stopTime is None
    assert float(md.defaultExperiment.stepSize) == 0.1
    with zipfile.ZipFile(gain_fmu) as z:
        assert b"stopTime" not in z.read("modelDescription.xml")


def test_library_exports_only_fmi_functions(gain_fmu, tmp_path):
    version = int(read_model_description(str(gain_fmu)).fmiVersion[0])
    platform = fmpy.platform if version == 2 else fmpy.platform_tuple
    with zipfile.ZipFile(gain_fmu) as z:
        z.extractall(tmp_path)
    lib = ctypes.CDLL(str(tmp_path / "binaries" / platform / f"Gain{fmpy.sharedLibraryExtension}"))
    assert hasattr(lib, f"fmi{version}DoStep")
    assert not hasattr(lib, "gain_law") and not hasattr(lib, "MODEL")


def test_fmpy_simulation_gives_k_times_u(gain_fmu):
    result = simulate_fmu(
        str(gain_fmu), stop_time=1.0, output_interval=0.1, start_values={"k": 4.0, "u": 1.5}
    )
    assert len(result) == 11 and result["time"][-1] == pytest.approx(1.0)
    np.testing.assert_array_equal(result["y"], np.full(11, 6.0))


def test_raw_steps_compute_y_and_report_time(raw):
    assert raw.set({"k": 4.0, "u": 1.5}) == OK
    assert raw.enter_init() == OK and raw.exit_init() == OK
    assert raw.get(["y", "time"]) == (OK, [6.0, 0.0])  # y is calculated at initialisation
    assert raw.set({"u": -2.0}) == OK
    assert raw.do_step(0.0, 0.25) == OK
    assert raw.get(["y", "time"]) == (OK, [-8.0, 0.25])
    assert raw.set({"k": 1.0}) == ERROR  # parameters are fixed after initialisation


def test_calculated_output_is_never_settable(raw):
    name = f"fmi{raw.version}Set{'Real' if raw.version == 2 else 'Float64'}"
    assert raw.set({"y": 1.0}) == ERROR  # Instantiated
    assert raw.last_message() == (
        f"{name}: y (value reference 1) is calculated by Gain and cannot be set"
    )
    assert raw.set({"u": 1.0}) == OK
    assert raw.enter_init() == OK
    assert raw.set({"y": 1.0}) == ERROR  # InitializationMode
    assert raw.exit_init() == OK
    assert raw.set({"u": 3.0, "y": 1.0}) == ERROR  # StepMode; the whole call changes nothing
    assert raw.get(["u", "y"]) == (OK, [1.0, 2.0])


def test_defines_reach_the_binary_and_an_fmi3_rebuild(gain_spec, tmp_path):
    spec = dataclasses.replace(gain_spec, defines=("GAIN_DEFAULT_K=3.5",))
    fmu = build_fmu(tmp_path / "Gain3.fmu", BuildOptions(3), spec)
    md = read_model_description(str(fmu))
    assert float(next(v for v in md.modelVariables if v.name == "k").start) == 3.5
    definitions = md.buildConfigurations[0].sourceFileSets[0].preprocessorDefinitions
    assert [(d.name, d.value) for d in definitions] == [("GAIN_DEFAULT_K", "3.5")]
    schema = Path(fmpy.__file__).parent / "schema" / "fmi3" / "fmi3BuildDescription.xsd"
    with zipfile.ZipFile(fmu) as z:
        build_description = etree.fromstring(z.read("sources/buildDescription.xml"))
    etree.XMLSchema(file=str(schema)).assertValid(build_description)
    unzipdir = (tmp_path / "unzipped").absolute()
    with zipfile.ZipFile(fmu) as z:
        z.extractall(unzipdir)
    shutil.rmtree(unzipdir / "binaries")
    (tmp_path / "cmake").mkdir()
    build_platform_binary(unzipdir, build_dir=tmp_path / "cmake")
    # no start value for k given: the rebuilt binary's own default must be the defined one
    result = simulate_fmu(str(unzipdir), stop_time=0.2, start_values={"u": 2.0})
    np.testing.assert_array_equal(result["y"], np.full(len(result), 7.0))


def test_missing_generated_source_is_named(tmp_path):
    with pytest.raises(BuildError, match="gain_law.c not found"):
        build_fmu(tmp_path / "Gain.fmu", BuildOptions(2), GAIN)
    assert list(tmp_path.iterdir()) == []


def test_spec_identifier_must_match_the_model(gain_spec, tmp_path):
    spec = dataclasses.replace(gain_spec, identifier="Other")
    with pytest.raises(BuildError, match="'Other' does not match .* 'Gain'"):
        build_fmu(tmp_path / "Other.fmu", BuildOptions(2), spec)


@pytest.mark.parametrize(
    "edit, complaint",
    [
        (
            ("INITIAL_CALCULATED", "INITIAL_NONE"),
            "'y' .* needs INITIAL_EXACT or INITIAL_CALCULATED",
        ),
        (("time_value_reference = VR_TIME", "time_value_reference = VR_U"), "time_value_reference"),
        (("GAIN_DEFAULT_K, -100.0", "GAIN_DEFAULT_K, 50.0"), "'k' .* start value outside"),
    ],
)
def test_inconsistent_variable_table_fails_the_build(gain_spec, tmp_path, edit, complaint):
    folder = tmp_path / "gain"
    shutil.copytree(GAIN_DIR, folder)
    binding = folder / "gain_binding.c"
    text = binding.read_text()
    assert edit[0] in text
    binding.write_text(text.replace(*edit))
    spec = dataclasses.replace(gain_spec, folder=folder)
    with pytest.raises(BuildError, match=complaint):
        build_fmu(tmp_path / "Gain.fmu", BuildOptions(2), spec)


def test_spec_rejects_paths_and_bad_names():
    with pytest.raises(ValueError, match="bare .c or .h file name"):
        ModelSpec(identifier="Gain", sources=("sub/gain.c",))
    with pytest.raises(ValueError, match="not a C identifier"):
        ModelSpec(identifier="my model", sources=("gain.c",))
    with pytest.raises(ValueError, match="NAME or NAME=VALUE"):
        ModelSpec(identifier="Gain", sources=("gain.c",), defines=("-O3",))


def test_non_finite_input_is_rejected_with_the_vessel_s_wording(raw):
    assert raw.set({"u": math.nan}) == ERROR
    assert "u = nan is not a finite number" in raw.last_message()
