"""The validation report folder and the validator's bad-input contract (issue 27 items 3, 9,
14): a killed validate leaves the previous report whole, two validates on one ``--report``
do not both run, bad input exits 2 with one line naming the option before any episode runs,
and a validation without thresholds says it was not judged."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cdrloa.cli import main as cli_main
from cdrloa.export import export

RUNS_DIR = Path(__file__).resolve().parent / "data" / "runs"  # tests/data/make_fixtures.py
pytestmark = [pytest.mark.usefixtures("library_fmu"), pytest.mark.slow]


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    return export(RUNS_DIR / "relative", tmp_path_factory.mktemp("rep"), fmu_versions=(2,))


def _base(exported, vessel_fmu) -> list[str]:
    return ["validate", "--policy", str(exported.onnx_path), "--fmu", str(vessel_fmu), "--quiet"]


def _bad(capsys, args, *named) -> None:
    started = time.perf_counter()
    assert cli_main(args) == 2, args
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    for word in named:
        assert word in err, (word, err)
    # refused before the episodes: random:100000 would take many minutes
    assert time.perf_counter() - started < 30.0


def test_bad_inputs_exit_2_with_one_line_naming_the_option(exported, vessel_fmu, tmp_path, capsys):
    base = [*_base(exported, vessel_fmu), "--scenarios", "random:100000"]
    _bad(capsys, [*base, "--seed", "-1"], "--seed")
    _bad(capsys, [*base, "--seed", str(2**63)], "--seed")
    _bad(capsys, [*base, "--families", "bogus"], "--families", "bogus")
    controller = exported.fmus[2]
    _bad(capsys, [*base, "--fmu", str(controller)], "--fmu", "Controller.fmu", "vessel")
    a_file = tmp_path / "report.txt"
    a_file.write_text("mine\n")
    _bad(capsys, [*base, "--report", str(a_file)], "--report", "not a folder")
    assert a_file.read_text() == "mine\n"
    # an existing folder that cannot be written (root writes anywhere but /proc)
    if os.geteuid() == 0:
        unwritable = Path("/proc/self")
    else:
        unwritable = tmp_path / "ro"
        unwritable.mkdir()
        unwritable.chmod(0o500)
    _bad(capsys, [*base, "--report", str(unwritable)], "--report", "not writable")


def _start(exported, vessel_fmu, report: Path) -> subprocess.Popen:
    """A validate that runs for a while (thousands of episodes) into ``report``."""
    args = [*_base(exported, vessel_fmu), "--scenarios", "random:5000:9", "--report", str(report)]
    return subprocess.Popen(
        [sys.executable, "-m", "cdrloa.cli", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait_for_lock(report: Path, proc: subprocess.Popen) -> None:
    for _ in range(600):
        lock = report / ".lock"
        if lock.is_file() and lock.read_text().split()[:1] == [str(proc.pid)]:
            return
        assert proc.poll() is None, proc.stderr.read()
        time.sleep(0.1)
    raise AssertionError("the validate never locked its report folder")


def test_sigkilled_validate_leaves_the_previous_report_and_a_second_one_is_refused(
    exported, vessel_fmu, tmp_path, capsys
):
    report = tmp_path / "report"
    assert (
        cli_main([*_base(exported, vessel_fmu), "--scenarios", "paper", "--report", str(report)])
        == 0
    )
    capsys.readouterr()
    before = {p.name: p.read_bytes() for p in report.iterdir() if p.is_file() and p.name != ".lock"}
    assert {"report.md", "summary.json", "episodes.csv"} <= set(before)
    # the grammar and the verdict of a validation without thresholds
    text = before["report.md"].decode()
    assert "**Verdict: NOT JUDGED**" in text and "1 episode in" in text
    assert json.loads(before["summary.json"])["verdict"] == "not judged"

    proc = _start(exported, vessel_fmu, report)
    try:
        _wait_for_lock(report, proc)
        # a second validate on the same folder is refused at once, naming the holder
        args = [*_base(exported, vessel_fmu), "--scenarios", "paper", "--report", str(report)]
        _bad(capsys, args, "--report", "in use", str(proc.pid))
        time.sleep(1.0)  # well into its episodes
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    after = {p.name: p.read_bytes() for p in report.iterdir() if p.is_file() and p.name != ".lock"}
    assert after == before  # the previous report, whole; no file of the killed run
    # the next validate cleans what the killed one left and writes its report
    assert cli_main([*args[:-2], "--report", str(report), "--scenarios", "random:2:4"]) == 0
    names = sorted(p.name for p in report.iterdir())
    assert not [n for n in names if n.endswith((".tmp", ".partial"))], names
    assert json.loads((report / "summary.json").read_text())["scenarios"] == "random:2:4"
