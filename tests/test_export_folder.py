"""An export folder holds one policy, whole or not at all (``cdrloa.export.pipeline``): a
partial export over a full one leaves nothing of the old policy, a new network leaves no
stale C, a failed export leaves no file behind, a killed one leaves the old export intact, and
two exports into one folder at once are refused by its lock (real processes, real SIGKILL)."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import time
import zipfile
from pathlib import Path

import pytest
import torch
from cli_process import cli

from cdrloa.cli import main
from cdrloa.export import ExportError, export

pytestmark = pytest.mark.slow  # each test exports committed runs (~5-15 s each)

REPO = Path(__file__).resolve().parent.parent
RUNS = REPO / "tests" / "data" / "runs"


def listing(folder: Path) -> set[str]:
    """Every file below ``folder`` but the lock, as relative paths."""
    return {
        str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file() and p.name != ".lock"
    }


def snapshot(folder: Path) -> dict[str, bytes]:
    """The folder's files (staging folders of exports aside) and their content."""
    names = (n for n in listing(folder) if not n.startswith(".export-"))
    return {name: (folder / name).read_bytes() for name in names}


def assert_one_policy(folder: Path) -> dict:
    """export.json lists exactly the files the folder holds (the lock aside), with their
    hashes, and every network file belongs to the one network it names."""
    manifest = json.loads((folder / "export.json").read_text())
    files = manifest["files"]
    assert listing(folder) == {*files, "export.json"}
    for name, digest in files.items():
        assert hashlib.sha256((folder / name).read_bytes()).hexdigest() == digest, name
    networks = sorted(p.name for p in folder.glob("c/cdrloa_qnet_*.c"))
    if manifest["c"] is None:
        assert networks == [] and not (folder / "c").exists()
    else:
        assert networks == [f"{manifest['c']['network_symbol']}.c"]
    assert set(manifest["fmus"].values()) <= {p.name for p in folder.glob("*.fmu")}
    return manifest


def wait_for_lock(folder: Path, proc: subprocess.Popen, what: str = "export") -> None:
    """Until ``proc`` holds ``folder``'s lock (it writes "pid role" into it)."""
    deadline = time.monotonic() + 120
    lock = folder / ".lock"
    while not (lock.exists() and lock.read_text().split() == [str(proc.pid), what]):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, f"{proc.pid} never locked {folder}"
        time.sleep(0.01)


def test_an_export_over_another_leaves_nothing_of_the_old_policy(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["export", str(RUNS / "paper"), "--out", str(out), "--fmi", "2"]) == 0
    first = assert_one_policy(out)
    from cdrloa.fmi.errors import FMUFileError
    from cdrloa.plant.vessel import Plant

    with pytest.raises(FMUFileError, match=r"Controller\.fmu is not a vessel FMU"):  # item 9
        Plant(out / "Controller.fmu", parameters={"disturbance_gain": 0.0})
    (out / "notes.txt").write_text("mine\n")  # a file of the user's: left alone
    # another network in full: its C replaces the old C, no stale cdrloa_qnet_<old>.c
    assert main(["export", str(RUNS / "relative"), "--out", str(out), "--fmi", "2"]) == 0
    (out / "notes.txt").unlink()
    second = assert_one_policy(out)
    assert second["c"]["network_symbol"] != first["c"]["network_symbol"]
    assert second["metadata"]["obs_mode"] == "relative"
    (out / "notes.txt").write_text("mine\n")
    capsys.readouterr()
    # a partial export: no Controller.fmu, no c/ of the old policy beside the new policy.onnx
    assert main(["export", str(RUNS / "paper"), "--out", str(out), "--no-c", "--quiet"]) == 0
    assert capsys.readouterr().out == ""  # --quiet
    assert (out / "notes.txt").read_text() == "mine\n"
    (out / "notes.txt").unlink()
    third = assert_one_policy(out)
    assert set(third["files"]) == {"policy.onnx", "README.md"} and third["fmus"] == {}
    assert third["metadata"]["obs_mode"] == "paper"


def nan_run(tmp_path: Path) -> Path:
    run = tmp_path / "nan-run"
    shutil.copytree(RUNS / "paper", run)
    state = torch.load(run / "policy.pt", weights_only=True)
    for tensor in state["q_net"].values():
        if tensor.is_floating_point():
            tensor.fill_(float("nan"))
    torch.save(state, run / "policy.pt")
    return run


def test_a_failed_export_leaves_no_file_behind(tmp_path, capsys):
    run = nan_run(tmp_path)
    fresh = tmp_path / "fresh"
    assert main(["export", str(run), "--out", str(fresh), "--no-c"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is not the trained policy" in err
    assert not fresh.exists()  # the folder it made is gone too
    # over an existing export: that export is left exactly as it was
    kept = tmp_path / "kept"
    export(RUNS / "paper", kept, c_code=False, fmu_versions=())
    before = snapshot(kept)
    with pytest.raises(ExportError, match="not the trained policy"):
        export(run, kept, c_code=False, fmu_versions=())
    assert snapshot(kept) == before
    assert sorted(p.name for p in kept.iterdir()) == [
        ".lock",
        "README.md",
        "export.json",
        "policy.onnx",
    ]


def test_a_c_folder_that_is_not_an_exports_is_refused_not_deleted(tmp_path, capsys):
    out = tmp_path / "project"
    (out / "c").mkdir(parents=True)
    (out / "c" / "main.c").write_text("int main(void) { return 0; }\n")
    assert main(["export", str(RUNS / "paper"), "--out", str(out), "--no-c"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{out / 'c'} holds files but no" in err
    assert (out / "c" / "main.c").is_file() and not (out / "policy.onnx").exists()


def test_two_exports_into_one_folder_the_second_is_refused_naming_the_first(tmp_path):
    out = tmp_path / "out"
    first = cli("export", str(RUNS / "paper"), "--out", str(out), "--fmi", "2")
    wait_for_lock(out, first)
    second = cli("export", str(RUNS / "relative"), "--out", str(out), "--no-c")
    _, err = second.communicate(timeout=300)
    assert first.poll() is None, "the first export ended too soon for this test"
    assert second.returncode == 2, err
    assert err.count("\n") == 1 and err.startswith("cdrloa export: error: ")
    assert f"in use by another export (pid {first.pid})" in err
    _, err = first.communicate(timeout=300)
    assert first.returncode == 0, err
    manifest = assert_one_policy(out)
    assert manifest["metadata"]["obs_mode"] == "paper"  # the first's, and only the first's


def test_a_killed_export_leaves_the_old_export_and_the_next_cleans_up(tmp_path):
    out = tmp_path / "out"
    export(RUNS / "relative", out, fmu_versions=())
    before = snapshot(out)
    proc = cli("export", str(RUNS / "paper"), "--out", str(out), "--fmi", "2")
    wait_for_lock(out, proc)
    deadline = time.monotonic() + 120
    while not list(out.glob(".export-*/policy.onnx")):  # generating into its staging folder
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    assert snapshot(out) == before  # the old export, whole
    assert list(out.glob(".export-*"))  # the dead export's staging folder
    export(RUNS / "paper", out, c_code=False, fmu_versions=())
    assert not list(out.glob(".export-*"))
    assert set(assert_one_policy(out)["files"]) == {"policy.onnx", "README.md"}


def test_export_sanitize_builds_instrumented_controller_and_sensors_fmus(tmp_path):
    out = tmp_path / "out"
    export(RUNS / "paper", out, fmu_versions=(2,))  # a plain export first: replaced whole
    assert main(["export", str(RUNS / "paper"), "--out", str(out), "--fmi", "2", "--sanitize"]) == 0
    manifest = assert_one_policy(out)
    assert manifest["sanitize"] is True
    assert manifest["fmus"] == {"2": "Controller-asan.fmu"}
    assert {"Controller-asan.fmu", "Sensors-asan.fmu"} <= set(manifest["files"])
    assert not (out / "Controller.fmu").exists()  # never taken for the deliverable
    for name, library in (("Controller-asan", "Controller"), ("Sensors-asan", "Sensors")):
        with zipfile.ZipFile(out / f"{name}.fmu") as fmu:
            binary = fmu.read(f"binaries/linux64/{library}.so")
        assert b"__asan_" in binary and b"__ubsan_" in binary, name
    # the next plain export removes the sanitized FMUs the manifest listed
    assert main(["export", str(RUNS / "paper"), "--out", str(out), "--no-c", "--quiet"]) == 0
    assert not list(out.glob("*.fmu"))
    assert_one_policy(out)


def test_an_edited_manifest_cannot_make_the_export_delete_outside_its_folder(tmp_path):
    out = tmp_path / "out"
    export(RUNS / "paper", out, c_code=False, fmu_versions=())
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    manifest = json.loads((out / "export.json").read_text())
    manifest["files"].update({"../victim.txt": "0", str(victim): "0", ".": "0", "..": "0"})
    (out / "export.json").write_text(json.dumps(manifest))
    export(RUNS / "paper", out, c_code=False, fmu_versions=())
    assert victim.read_text() == "precious\n" and out.is_dir()


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write anywhere")
def test_an_unwritable_out_is_refused_before_any_work(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    assert main(["export", str(RUNS / "paper"), "--out", str(locked / "x"), "--no-c"]) == 2
    assert "permission denied" in capsys.readouterr().err
