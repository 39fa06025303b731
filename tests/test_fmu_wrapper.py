"""cdrloa.fmi.fmu, the generic co-simulation wrapper, on the real vessel FMUs through fmpy: ports
reproduce the plant, bad files and bad values raise named errors, divergence and use after
close are exceptions (not crashes), instances keep their log messages apart, and stale
extraction directories of dead processes are cleaned up."""

from __future__ import annotations

import logging
import math
import os
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

import numpy as np
import pytest

from cdrloa.fmi.extraction import remove_stale_extractions
from cdrloa.fmi.fmu import FMU, FMUDiverged, FMUError, FMUFileError, FMUInputError
from cdrloa.plant import INPUTS, OUTPUTS, Plant

BLOW_UP = {"X_uuu": 100.0, "X_absu_u": 0.0}  # as in test_error_contract: surge grows unbounded
THRUSTS = np.random.default_rng(3).uniform([-5, -5], [25, 5], size=(150, 2))


def own_extraction_dirs() -> set[Path]:
    return set(Path(tempfile.gettempdir()).glob(f"cdrloa-fmu-{os.getpid()}-*"))


def ported_trajectory(fmu: FMU, start: dict, h: float) -> np.ndarray:
    inputs, outputs = fmu.port(INPUTS), fmu.port(OUTPUTS)
    fmu.reset(start)
    rows = []
    for tau in THRUSTS:
        inputs.values[:] = tau
        fmu.set(inputs)
        fmu.do_step(h)
        rows.append(fmu.get(outputs).copy())
    return np.array(rows)


def test_ports_give_the_plant_trajectory(any_fmu):
    start = {"x": 1.0, "psi": 0.3}
    with FMU(any_fmu, parameters={"disturbance_gain": 0.5}) as fmu:
        ours = ported_trajectory(fmu, start, 0.25)
        assert fmu.time == pytest.approx(0.25 * len(THRUSTS))
        again = ported_trajectory(fmu, start, 0.25)  # reset reproduces it
    with Plant(any_fmu, step_size=0.25, parameters={"disturbance_gain": 0.5}) as plant:
        plant.reset(initial_state=start)
        expected = np.array([plant.step(*tau).copy() for tau in THRUSTS])
    assert np.abs(ours[-1]).max() > 1.0
    np.testing.assert_array_equal(ours, expected)
    np.testing.assert_array_equal(again, expected)


def test_fmi_version_and_model_description(vessel_fmu, vessel_fmu3):
    for path, version, float_type in ((vessel_fmu, 2, "Real"), (vessel_fmu3, 3, "Float64")):
        with FMU(path) as fmu:
            assert fmu.fmi_version == version
            assert fmu.model_description.fmiVersion.startswith(str(version))
            assert fmu.variables["tau_u"].type == float_type
            assert "disturbance_gain" in fmu.parameter_names
            assert fmu.step_size == 0.1  # the DefaultExperiment's stepSize


def test_get_returns_a_read_only_view_that_the_next_get_overwrites(any_fmu):
    with FMU(any_fmu) as fmu:
        inputs, outputs = fmu.port(["tau_u", "tau_r"]), fmu.port(OUTPUTS)
        fmu.reset()
        inputs.values[:] = (20.0, 1.0)
        fmu.set(inputs)
        fmu.do_step()  # the default step size
        first = fmu.get(outputs)
        kept = first.copy()
        with pytest.raises(ValueError):
            first[0] = 1.0
        fmu.do_step()
        second = fmu.get(outputs)
        assert second is first and not np.array_equal(second, kept)
        assert fmu.get_value("u") == second[3]
        fmu.set_values({"tau_u": -3.0, "tau_r": 0.5})
        assert fmu.get(inputs).tolist() == [-3.0, 0.5]
        assert fmu.time == pytest.approx(0.2)


def rewrite(src: Path, dst: Path, *, drop: str = "", rename=lambda name: name) -> Path:
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            if item.filename != drop:
                zout.writestr(rename(item.filename), zin.read(item.filename))
    return dst


def other_platform(name: str) -> str:
    parts = name.split("/")
    if parts[0] == "binaries" and len(parts) > 2:
        parts[1] = "no-such-platform"
    return "/".join(parts)


@pytest.mark.parametrize(
    "make, problem",
    [
        (lambda fmu, p: p, "no FMU at"),
        (lambda fmu, p: p.write_text("not a zip"), "not a readable zip archive"),
        (lambda fmu, p: rewrite(fmu, p, drop="modelDescription.xml"), "no modelDescription.xml"),
        (
            lambda fmu, p: rewrite(fmu, p, rename=other_platform),
            r"no binary for this platform: binaries/\S+/Vessel\.\w+ is missing "
            r"\(it has binaries for no-such-platform\)",
        ),
    ],
    ids=["missing", "not-a-zip", "no-model-description", "no-binary-for-this-platform"],
)
def test_bad_files_raise_fmu_file_error_naming_the_problem(any_fmu, tmp_path, make, problem):
    path = tmp_path / "Bad.fmu"
    make(any_fmu, path)
    before = own_extraction_dirs()
    with pytest.raises(FMUFileError, match=problem) as info:
        FMU(path)
    assert str(path) in str(info.value)
    assert own_extraction_dirs() == before  # nothing extracted, nothing left behind


def test_a_missing_file_is_also_a_file_not_found_error(tmp_path):
    with pytest.raises(FileNotFoundError):
        FMU(tmp_path / "nope.fmu")


def test_rejected_values_leave_the_instance_usable(any_fmu):
    with FMU(any_fmu) as fmu:
        inputs, state = fmu.port(INPUTS), fmu.port(OUTPUTS)
        fmu.reset()
        inputs.values[:] = (10.0, 0.0)
        fmu.set(inputs)
        fmu.do_step(0.1)
        good = fmu.get(state).copy()

        rejected = [
            (lambda: fmu.port(["tau_u", "thrust"]), "unknown FMU variable 'thrust'"),
            (lambda: fmu.get_value("thrust"), "unknown FMU variable 'thrust'"),
            (lambda: fmu.set_values({"tau_u": "full"}), "tau_u = 'full' must be a number"),
            (lambda: fmu.set_values({"tau_u": 1e4}), "tau_u = 10000 is out of range"),
            (lambda: fmu.set_parameters({"m": -1.0}), r"m = -1 is out of range \[0.001"),
            (lambda: fmu.set_parameters({"mass": 1.0}), "not FMU parameters"),
            (lambda: fmu.do_step(0.0), "communicationStepSize = 0.0 must be positive"),
            (lambda: fmu.do_step(-1.0), "communicationStepSize = -1.0"),
            (lambda: fmu.do_step(math.inf), "communicationStepSize = inf"),
            (lambda: fmu.do_step("0.1"), "communicationStepSize = '0.1'"),
        ]
        for call, message in rejected:
            with pytest.raises(FMUInputError, match=message):
                call()
        for bad in (math.nan, 2000.0):  # rejected by the FMU itself
            inputs.values[:] = (bad, 0.0)
            with pytest.raises(FMUInputError, match=f"tau_u = {bad:g} is") as info:
                fmu.set(inputs)
            assert info.value.status == 3 and info.value.messages
        with pytest.raises(FMUInputError, match="communicationStepSize = nan"):
            fmu.do_step(math.nan)
        assert fmu.parameters == {} and fmu.time == pytest.approx(0.1)
        np.testing.assert_array_equal(fmu.get(state), good)  # nothing was applied

        inputs.values[:] = (10.0, 0.0)
        fmu.set(inputs)
        fmu.do_step(0.1)  # stepping goes on
        assert fmu.get(state)[0] > good[0] and fmu.time == pytest.approx(0.2)


def test_rejected_start_values_leave_the_simulation_as_it_was(any_fmu):
    with FMU(any_fmu, parameters={"disturbance_gain": 0.0}) as fmu:  # at rest, x stays
        fmu.reset({"x": 2.0})
        fmu.do_step(0.1)
        with pytest.raises(FMUInputError, match="unknown FMU variable 'z'"):
            fmu.reset({"z": 1.0})
        with pytest.raises(FMUInputError, match="x = None must be a number"):
            fmu.reset({"x": None})
        fmu.do_step(0.1)
        assert fmu.time == pytest.approx(0.2) and fmu.get_value("x") == 2.0


def test_failed_reset_keeps_the_last_good_parameters(any_fmu):
    with FMU(any_fmu, parameters={"disturbance_gain": 0.0}) as fmu:
        fmu.reset()
        fmu.set_parameters({"X_udot": 30.0})  # in range, but the mass matrix is not definite
        with pytest.raises(FMUError, match="m11") as info:
            fmu.reset()
        assert info.value.function == "exitInitializationMode"
        assert not isinstance(info.value, FMUInputError)
        assert fmu.parameters == {"disturbance_gain": 0.0}
        with pytest.raises(FMUError, match=r"call reset\(\) first"):
            fmu.do_step(0.1)
        fmu.reset()  # a clean instantiated state: the good parameters work again
        fmu.do_step(0.1)
        assert fmu.get_value("disturbance_gain") == 0.0


def test_discard_raises_diverged_with_the_last_good_time(any_fmu):
    with FMU(any_fmu, parameters=BLOW_UP) as fmu:
        inputs, state = fmu.port(INPUTS), fmu.port(OUTPUTS)
        fmu.reset()
        inputs.values[:] = (1000.0, 0.0)
        fmu.set(inputs)
        with pytest.raises(FMUDiverged, match="diverged") as info:
            for _ in range(100):
                fmu.do_step(0.1)
        error = info.value
        assert error.status == 2 and error.function == "doStep"
        assert 0.0 < error.time < 10.0 and fmu.time == error.time
        assert any("diverged" in m for m in error.messages)
        assert np.all(np.isfinite(fmu.get(state)))  # the FMU keeps its last good state
        with pytest.raises(FMUError, match="reset") as again:
            fmu.do_step(0.1)
        assert not isinstance(again.value, FMUDiverged)
        fmu.set_parameters({"X_uuu": -5.8664})
        fmu.reset()
        fmu.do_step(0.1)
        assert fmu.time == pytest.approx(0.1)


def test_use_after_close_raises_instead_of_crashing(any_fmu):
    before = own_extraction_dirs()
    fmu = FMU(any_fmu)
    (extraction_dir,) = own_extraction_dirs() - before
    inputs, state = fmu.port(INPUTS), fmu.port(OUTPUTS)
    fmu.reset()
    fmu.close()
    assert fmu.closed and not extraction_dir.exists()
    calls = [
        lambda: fmu.do_step(0.1),
        lambda: fmu.set(inputs),
        lambda: fmu.get(state),
        lambda: fmu.get_value("x"),
        lambda: fmu.set_values({"tau_u": 1.0}),
        lambda: fmu.reset(),
        lambda: fmu.port(["x"]),
    ]
    for call in calls:
        with pytest.raises(FMUError, match="closed"):
            call()
    fmu.close()  # closing twice is fine
    with FMU(any_fmu) as other:
        pass
    assert other.closed


def test_a_port_works_only_with_its_own_instance(any_fmu):
    with FMU(any_fmu, instance_name="a") as a, FMU(any_fmu, instance_name="b") as b:
        port = a.port(INPUTS)
        with pytest.raises(FMUInputError, match="another FMU instance"):
            b.set(port)


def test_two_instances_keep_their_log_messages_apart(any_fmu, caplog):
    caplog.set_level(logging.DEBUG, logger="cdrloa.fmu")
    a, b = FMU(any_fmu, instance_name="a"), FMU(any_fmu, instance_name="b")
    try:
        a.reset()
        b.reset()
        pa, pb = a.port(["tau_u"]), b.port(["tau_r"])
        pa.values[0] = math.nan
        pb.values[0] = 2000.0
        with pytest.raises(FMUInputError) as error_a:
            a.set(pa)
        with pytest.raises(FMUInputError) as error_b:
            b.set(pb)
        assert error_a.value.instance_name == "a" and error_b.value.instance_name == "b"
        assert ["tau_u = nan" in m for m in error_a.value.messages] == [True]
        assert ["tau_r = 2000" in m for m in error_b.value.messages] == [True]
        logged = [r.getMessage() for r in caplog.records if r.name == "cdrloa.fmu"]
        assert any(m.startswith("[a]") and "tau_u = nan" in m for m in logged)
        assert any(m.startswith("[b]") and "tau_r = 2000" in m for m in logged)
        assert not any(m.startswith("[a]") and "tau_r" in m for m in logged)
        b.close()
        del b
        pa.values[0] = math.inf
        with pytest.raises(FMUInputError, match="tau_u = inf") as again:  # b's routing is gone
            a.set(pa)
        assert len(again.value.messages) == 1
    finally:
        a.close()


def dead_pid() -> int:
    child = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    return int(child.stdout)


@pytest.mark.skipif(os.name != "posix", reason="stale-directory cleanup is POSIX only")
def test_stale_extraction_dirs_of_dead_processes_are_removed(vessel_fmu, tmp_path):
    copy = shutil.copy(vessel_fmu, tmp_path / "Vessel.fmu")  # a file no open instance shares
    tmp = Path(tempfile.gettempdir())
    stale = tmp / f"cdrloa-fmu-{dead_pid()}-test"
    alive = tmp / f"cdrloa-fmu-{os.getppid()}-test"  # our parent is alive
    unrelated = tmp / "cdrloa-fmu-notapid-test"
    try:
        for d in (stale, alive, unrelated):
            (d / "binaries").mkdir(parents=True)
            (d / "binaries" / "lib.so").write_bytes(b"x")
        with FMU(copy):  # opening a new extraction cleans up
            assert not stale.exists()
        assert alive.exists() and unrelated.exists()
        assert stale not in remove_stale_extractions()
    finally:
        for d in (stale, alive, unrelated):
            shutil.rmtree(d, ignore_errors=True)


# --- one extraction shared by the instances of a file --------------------------------------------


def stepped(fmu: FMU, scale: float, steps: int = 40) -> np.ndarray:
    inputs, outputs = fmu.port(INPUTS), fmu.port(OUTPUTS)
    rows = []
    for tau in THRUSTS[:steps] * scale:
        inputs.values[:] = tau
        fmu.set(inputs)
        fmu.do_step(0.25)
        rows.append(fmu.get(outputs).copy())
    return np.array(rows)


def test_instances_of_one_file_share_one_extraction_with_states_of_their_own(any_fmu):
    before = own_extraction_dirs()
    fmus = [FMU(any_fmu, instance_name=f"lane{k}") for k in range(32)]
    try:
        (shared,) = own_extraction_dirs() - before
        for k, fmu in enumerate(fmus):
            fmu.reset({"x": float(k)})
        rows = {k: [] for k in range(len(fmus))}
        for i in range(20):  # interleaved: one instance's step must not move another
            for k, fmu in enumerate(fmus):
                inputs, outputs = fmu.port(INPUTS), fmu.port(OUTPUTS)
                inputs.values[:] = THRUSTS[i] * (1 + 0.05 * k)
                fmu.set(inputs)
                fmu.do_step(0.25)
                rows[k].append(fmu.get(outputs).copy())
        for k in (0, 7, 31):
            fmus[k].reset({"x": float(k)})
            np.testing.assert_array_equal(stepped(fmus[k], 1 + 0.05 * k, 20), np.array(rows[k]))
        assert len({rows[k][-1][0] for k in rows}) == len(fmus)
    finally:
        for fmu in fmus:
            fmu.close()
    assert not shared.exists()


def test_instances_close_in_any_order_and_the_last_removes_the_extraction(any_fmu):
    before = own_extraction_dirs()
    first, middle, last = (FMU(any_fmu, instance_name=n) for n in ("first", "middle", "last"))
    (shared,) = own_extraction_dirs() - before
    expected = None
    with FMU(any_fmu) as alone:
        alone.reset()
        expected = stepped(alone, 1.0)
    first.close()  # the instance whose library binding the others use goes first
    assert shared.exists()
    later = FMU(any_fmu, instance_name="later")  # joins the open extraction
    assert own_extraction_dirs() - before == {shared}
    for fmu in (middle, later, last):
        fmu.reset()
        np.testing.assert_array_equal(stepped(fmu, 1.0), expected)
    middle.close()
    last.close()
    assert shared.exists() and not later.closed
    later.close()
    assert not shared.exists() and own_extraction_dirs() == before
    with FMU(any_fmu) as again:  # a fresh extraction after the last one went
        again.reset()
        np.testing.assert_array_equal(stepped(again, 1.0), expected)
    assert own_extraction_dirs() == before


def test_a_changed_file_gets_an_extraction_of_its_own(vessel_fmu, tmp_path):
    path = tmp_path / "Vessel.fmu"
    shutil.copy(vessel_fmu, path)
    before = own_extraction_dirs()
    old = FMU(path, instance_name="old")
    (old_dir,) = own_extraction_dirs() - before
    rewrite(vessel_fmu, tmp_path / "rebuilt.fmu")  # the same content, a new file
    os.replace(tmp_path / "rebuilt.fmu", path)
    with FMU(path, instance_name="new"):
        assert len(own_extraction_dirs() - before) == 2
    assert old_dir.exists()
    old.reset()
    old.do_step(0.1)
    old.close()
    assert own_extraction_dirs() == before


def test_an_fmu_instantiable_once_per_process_gets_an_extraction_per_instance(vessel_fmu, tmp_path):
    path = tmp_path / "Once.fmu"
    with zipfile.ZipFile(vessel_fmu) as zin, zipfile.ZipFile(path, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "modelDescription.xml":
                data = data.replace(
                    b'canBeInstantiatedOnlyOncePerProcess="false"',
                    b'canBeInstantiatedOnlyOncePerProcess="true"',
                )
                assert b'canBeInstantiatedOnlyOncePerProcess="true"' in data
            zout.writestr(item, data)
    before = own_extraction_dirs()
    a, b = FMU(path, instance_name="a"), FMU(path, instance_name="b")
    dirs = own_extraction_dirs() - before
    assert len(dirs) == 2
    a.close()
    assert len(own_extraction_dirs() - before) == 1
    b.reset()
    b.do_step(0.1)
    b.close()
    assert own_extraction_dirs() == before


def test_instances_made_by_several_threads_at_once_share_one_extraction(vessel_fmu):
    from concurrent.futures import ThreadPoolExecutor

    before, cwd = own_extraction_dirs(), os.getcwd()
    with ThreadPoolExecutor(4) as pool:
        fmus = list(pool.map(lambda k: FMU(vessel_fmu, instance_name=f"t{k}"), range(24)))
    try:
        # fmpy changes the (process-wide) working directory while it loads a library
        assert os.getcwd() == cwd
        assert len(own_extraction_dirs() - before) == 1
        for fmu in fmus:
            fmu.reset()
        results = {stepped(fmu, 1.0, 10)[-1].tobytes() for fmu in fmus}
        assert len(results) == 1
    finally:
        with ThreadPoolExecutor(4) as pool:
            list(pool.map(FMU.close, fmus))
    assert own_extraction_dirs() == before


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
def test_a_forked_child_neither_removes_nor_reuses_its_parents_extraction(vessel_fmu):
    before = own_extraction_dirs()
    parent = FMU(vessel_fmu, instance_name="parent")
    (parent_dir,) = own_extraction_dirs() - before
    pid = os.fork()
    if pid == 0:  # the child: its own extraction, and closing the inherited copy keeps the dir
        code = 1
        try:
            with FMU(vessel_fmu, instance_name="child") as child:
                mine = set(Path(tempfile.gettempdir()).glob(f"cdrloa-fmu-{os.getpid()}-*"))
                child.reset()
                child.do_step(0.1)
            parent.close()
            gone = not any(d.exists() for d in mine)
            code = 0 if len(mine) == 1 and gone and parent_dir.exists() else 1
        finally:
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    try:
        assert os.waitstatus_to_exitcode(status) == 0
        assert parent_dir.exists()
        parent.reset()
        parent.do_step(0.1)
    finally:
        parent.close()
    assert not parent_dir.exists()
