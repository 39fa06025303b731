"""Shared fixtures: the vessel FMUs, built once per test session from this checkout, and the
fixture runs exported to ONNX once.

CDRLOA_TEST_FMU2 / CDRLOA_TEST_FMU3 point the suite at prebuilt FMUs instead (the sanitizer
test uses this to rerun the error-contract tests against an ASan/UBSan build).

Tests that create the environment or a ``Plant`` without an FMU path (``gym.make(ENV_ID)``,
``train(...)``) use ``library_fmu``, so they run on the session's build instead of building
``build/Vessel.fmu`` inside the checkout (which another test run, or an edit of fmu_build/,
may be rebuilding at the same moment).

``slow`` (tests over ~4 s; ``make test-fast`` = ``pytest -m "not slow"`` skips them): tests in
files of this suite mark themselves; SLOW below adds the marker to those whose files do not.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from cdrloa.export import export
from cdrloa.fmi.builder import BuildOptions, build_fmu

# Tests over ~4 s (``pytest --durations=30``) in files that do not mark themselves ``slow``:
# node id (or a file: all its tests, when the cost is a module fixture they share) -> the cost.
SLOW = {
    "tests/test_controller_fmu.py": "exports the fixture runs' Controller FMUs (~16 s fixture)",
    "tests/test_cosim.py": "exports the fixture runs, Sensors FMUs, co-simulation (~16 s)",
    "tests/test_export.py": "exports the fixture runs, 10,000 recorded observations (~13 s)",
    "tests/test_embedded.py": "exports, cross-compiles, runs QEMU (~13 s fixture)",
    "tests/test_export_figures.py": "exports with C, builds the kit image, runs QEMU (~35 s)",
    "tests/test_contract.py": "exports the fixture runs and a Controller FMU (~40 s)",
    "tests/test_contract_loop.py": "exports the fixture runs, 120 episodes twice (~18 s)",
    "tests/test_run_integrity.py::test_a_trainer_killed_at_random_moments_resumes_to_the_"
    "uninterrupted_result": "kills a trainer at random moments and resumes it (~25 s)",
    "tests/test_run_integrity.py::test_a_resume_rewrite_that_dies_midway_leaves_the_history_"
    "intact": "~12 s",
    "tests/test_run_integrity.py::test_two_trainers_on_one_out_one_is_refused_naming_the_"
    "other": "~5 s",
    "tests/test_cli.py::test_demo_trains_and_compares": "the demo end to end (~12 s)",
    "tests/test_validate.py::test_torch_onnx_and_fmu_cosimulation_fly_identical_episodes": "~8 s",
}


@pytest.hookimpl(tryfirst=True)  # before -m "not slow" deselects
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    matched = set()
    for item in items:
        for key in SLOW:
            if item.nodeid == key or item.nodeid.startswith((f"{key}::", f"{key}[")):
                item.add_marker(pytest.mark.slow)
                matched.add(key)
    files = {item.nodeid.split("::")[0] for item in items}
    stale = [k for k in SLOW if k not in matched and k.split("::")[0] in files]
    if stale:  # a renamed test: its entry would silently stop marking it
        config.issue_config_time_warning(
            pytest.PytestConfigWarning(f"tests/conftest.py SLOW names no collected test: {stale}"),
            stacklevel=2,
        )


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


@pytest.fixture
def library_fmu(vessel_fmu, monkeypatch) -> Path:
    """The session's FMI 2.0 ``vessel_fmu`` standing in for the library's own build: ``Plant()``
    and so ``gym.make(ENV_ID)`` without an ``fmu_path`` get it instead of calling ``ensure_fmu``
    (other models and FMI versions still go to ``ensure_fmu``)."""
    import cdrloa.fmi.builder

    ensure_fmu = cdrloa.fmi.builder.ensure_fmu

    def session_fmu(fmi_version: int = 2, model=cdrloa.fmi.builder.VESSEL) -> Path:
        if fmi_version == 2 and model == cdrloa.fmi.builder.VESSEL:
            return vessel_fmu
        return ensure_fmu(fmi_version, model)

    # everything in-process asks fmu_builder.ensure_fmu (by attribute), so one patch serves all
    monkeypatch.setattr(cdrloa.fmi.builder, "ensure_fmu", session_fmu)
    return vessel_fmu


@pytest.fixture(scope="session", params=[2, 3], ids=["fmi2", "fmi3"])
def any_fmu(request, vessel_fmu, vessel_fmu3) -> Path:
    """Each FMI version in turn."""
    return vessel_fmu if request.param == 2 else vessel_fmu3


@pytest.fixture(scope="module")
def ray_started(request):
    """A local Ray on 127.0.0.1 with 2 CPUs for one test module; the module's own functions
    travel to the workers by value (Ray's workers cannot import a test module)."""
    from cdrloa.backend import BackendError
    from cdrloa.backend.ray_backend import import_ray

    try:
        ray = import_ray()
    except BackendError as exc:
        pytest.skip(str(exc))
    from ray import cloudpickle

    cloudpickle.register_pickle_by_value(request.module)
    ray.init(num_cpus=2, include_dashboard=False)
    yield ray
    ray.shutdown()
    cloudpickle.unregister_pickle_by_value(request.module)


FIXTURE_RUNS = Path(__file__).resolve().parent / "data" / "runs"  # tests/data/make_fixtures.py


@pytest.fixture(scope="session")
def onnx_exports(tmp_path_factory) -> dict:
    """The two fixture runs (paper and relative observation) exported once, policy.onnx only;
    tests read them and write their edits elsewhere."""
    return {
        mode: export(
            FIXTURE_RUNS / mode,
            tmp_path_factory.mktemp(f"onnx-{mode}"),
            c_code=False,
            fmu_versions=(),
        )
        for mode in ("paper", "relative")
    }


@pytest.fixture(scope="session")
def onnx_files(onnx_exports) -> dict[str, Path]:
    return {mode: result.onnx_path for mode, result in onnx_exports.items()}
