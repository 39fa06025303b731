"""``cdrloa validate --controller-fmu … --order jacobi --step H`` and ``cdrloa export-ssp
--step H``: a communication step shorter than the control interval, our master against
libcosim (its fixed-step algorithm on the SSP file we write), and the bad-input exits."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cdrloa.cli import main as cli_main
from cdrloa.cosim.ssp import read_ssd, run_ssp_libcosim, write_ssp
from cdrloa.export import export
from cdrloa.validate.command import open_fmu_loop, validate

pytest.importorskip("libcosimpy")
pytestmark = pytest.mark.usefixtures("library_fmu")
RUNS_DIR = Path(__file__).resolve().parent / "data" / "runs"  # tests/data/make_fixtures.py
H = 0.1
EVERY = 5  # communication steps per 0.5 s control interval


@pytest.fixture(scope="module")
def controller_fmu(tmp_path_factory) -> Path:
    result = export(RUNS_DIR / "relative", tmp_path_factory.mktemp("step"), fmu_versions=(2,))
    return result.fmus[2]


def test_jacobi_at_a_short_step_equals_libcosim(controller_fmu, vessel_fmu, tmp_path):
    """Each episode of the validator at H = 0.1 s (judged at the control instants) is
    libcosim's run of the same SSP episode at H = 0.1 s: same actions, states within 1e-9."""
    outcome = validate(
        controller_fmu=controller_fmu,
        fmu=vessel_fmu,
        scenarios="random:3:21",
        disturbance="0.5",
        order="jacobi",
        step=H,
        report=tmp_path / "report",
        figures=False,
    )
    nominal = outcome.results[0]
    assert len(nominal.traces) == 3
    system, _, close = open_fmu_loop(controller_fmu, vessel_fmu)
    try:
        for i, (scenario, ours) in enumerate(zip(nominal.scenarios, nominal.traces, strict=True)):
            ssp = write_ssp(
                system, scenario, tmp_path / f"{i}.ssp", disturbance_gain=0.5, steps=50 * EVERY, h=H
            )
            assert read_ssd(ssp)["step_size"] == H
            theirs = run_ssp_libcosim(ssp).at_control_instants(EVERY)
            assert len(ours.actions) == len(theirs.actions) == 50
            assert np.array_equal(ours.actions, theirs.actions), scenario.name
            assert np.array_equal(ours.taus, theirs.taus), scenario.name
            assert np.max(np.abs(ours.states - theirs.states)) <= 1e-9, scenario.name
            assert np.array_equal(ours.collided, theirs.collided), scenario.name
    finally:
        close()
    summary = json.loads((tmp_path / "report" / "summary.json").read_text())
    assert summary["coupling"] == "jacobi" and summary["communication_step_s"] == H
    # Jacobi lags each hop by H: the report says so in the run's timing
    assert summary["runs"][0]["actuation_delay_s"] == H
    assert summary["runs"][0]["sensor_latency_s"] == H


def _exit(capsys, args) -> tuple[int, str]:
    code = cli_main(args)
    err = capsys.readouterr().err.strip()
    return code, err


def test_a_step_that_does_not_divide_the_interval_exits_2(controller_fmu, vessel_fmu, capsys):
    base = ["validate", "--fmu", str(vessel_fmu), "--scenarios", "random:1", "--quiet"]
    fmu = ["--controller-fmu", str(controller_fmu), "--order", "jacobi"]
    for step in ("0.3", "0", "-0.1", "nan", "0.7"):
        code, err = _exit(capsys, [*base, *fmu, "--step", step])
        assert code == 2 and len(err.splitlines()) == 1 and "--step" in err, (step, err)
    policy = controller_fmu.parent / "policy.onnx"
    code, err = _exit(capsys, [*base, "--policy", str(policy), "--step", "0.1"])
    assert code == 2 and len(err.splitlines()) == 1 and "--step" in err, err


def test_export_ssp_writes_the_step_as_the_default_experiment(
    controller_fmu, vessel_fmu, tmp_path, capsys
):
    out = tmp_path / "system.ssp"
    args = ["export-ssp", "--controller-fmu", str(controller_fmu), "--fmu", str(vessel_fmu)]
    assert cli_main([*args, "--out", str(out), "--step", "0.1", "--check-libcosim"]) == 0
    info = read_ssd(out)
    assert info["step_size"] == H and info["stop_time"] == pytest.approx(25.0)
    code, err = _exit(capsys, [*args, "--out", str(tmp_path / "bad.ssp"), "--step", "0.3"])
    assert code == 2 and len(err.splitlines()) == 1 and "--step" in err, err
    assert not (tmp_path / "bad.ssp").exists()
