"""`cdrloa demo`: the README's main job, end to end on a small budget."""

from __future__ import annotations

from cdrloa.cli import main


def test_demo_open_loop_only(tmp_path, capsys):
    assert main(["demo", "--episodes", "0"]) == 0  # the library's own vessel FMU
    out = capsys.readouterr().out
    assert "final state x = " in out and "t = 20 s" in out


def test_demo_trains_and_compares(tmp_path, capsys):
    args = ["demo", "--episodes", "3", "--quiet"]
    assert main([*args, "--out", str(tmp_path / "run")]) == 0
    out = capsys.readouterr().out
    assert "DQN: success" in out and "rule-based: success" in out
    assert (tmp_path / "run" / "trajectory.png").stat().st_size > 1000
    export = tmp_path / "run" / "export"
    for name in ("policy.onnx", "Controller.fmu", "Controller3.fmu", "export.json"):
        assert (export / name).is_file() and str(export / name) in out
    report = tmp_path / "run" / "validation" / "report.md"
    assert f"validation report: {report}" in out and report.is_file()
    assert "perturbed start   50 episodes" in out


def test_demo_rejects_a_bad_step(tmp_path, capsys):
    assert main(["demo", "--step", "0", "--episodes", "0"]) == 2
    assert "--step = 0.0 must be positive" in capsys.readouterr().err


def test_demo_fmu_is_an_input_as_in_validate(tmp_path, capsys):
    # issue 27 item 15: --fmu names a vessel FMU to use, as in validate/export-ssp; a missing one
    # is bad input (exit 2, one line naming it), never silently built there
    missing = tmp_path / "V.fmu"
    assert main(["demo", "--fmu", str(missing), "--episodes", "0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"--fmu {missing}: no such vessel FMU" in err
    assert not missing.exists()


# --- bad input: exit 2 and one line naming the file, never a traceback ----------------------------

import os  # noqa: E402 (these tests were appended; the imports above belong to the demo tests)

import pytest  # noqa: E402


def _train_config(tmp_path, extra: str = "") -> str:
    path = tmp_path / "run.toml"
    path.write_text('name = "cli"\nepisodes = 1\n' + extra)
    return str(path)


def test_train_with_a_scenario_outside_the_fmu_range_exits_2(tmp_path, capsys):
    scenario = tmp_path / "far.json"
    scenario.write_text('{"start": {"x": 2e6, "y": 0}, "goal": {"x": 9, "y": 9}}')
    config = _train_config(tmp_path, f'[env]\nscenario = "{scenario}"\n')
    assert main(["train", "--config", config, "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("cdrloa train: error: ") and "Traceback" not in err
    assert f"{scenario}: start.x = 2000000.0 is outside" in err


def test_train_with_a_hostile_scenario_file_exits_2(tmp_path, capsys):
    scenario = tmp_path / "deep.json"
    scenario.write_text("[" * 100_000 + "]" * 100_000)
    config = _train_config(tmp_path, f'[env]\nscenario = "{scenario}"\n')
    assert main(["train", "--config", config, "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert f"{scenario}: malformed JSON: arrays/tables nested too deeply" in capsys.readouterr().err


@pytest.mark.parametrize("content", [b"", b"\x00\x01garbage" * 100])
def test_resume_from_an_unreadable_checkpoint_exits_2(tmp_path, capsys, content):
    out = tmp_path / "o"
    out.mkdir()
    (out / "checkpoint.pt").write_bytes(content)
    config = _train_config(tmp_path)
    assert main(["train", "--config", config, "--out", str(out), "--resume", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("cdrloa train: error: ") and str(out / "checkpoint.pt") in err
    assert len(err) < 800


def test_a_run_directory_in_use_exits_2_naming_the_holder(tmp_path, capsys):
    from cdrloa.training.rundir import lock_run_dir

    out = tmp_path / "o"
    with lock_run_dir(out):
        assert main(["train", "--config", _train_config(tmp_path), "--out", str(out)]) == 2
    assert f"in use by another trainer (pid {os.getpid()})" in capsys.readouterr().err


# --- first contact: the light subcommands do not import torch -----------------------------------

import subprocess  # noqa: E402
import sys  # noqa: E402

LIGHT = """
import sys
from cdrloa.cli import build_parser, main
build_parser()
assert "torch" not in sys.modules, "build_parser imported torch"
rc = main(["build-fmu", "--out", "/dev/null/Vessel.fmu"])  # bad input: /dev/null is no folder
assert rc == 2, rc
assert "torch" not in sys.modules, "reporting a build-fmu error imported torch"
"""


def test_build_parser_and_a_failing_build_fmu_do_not_import_torch():
    result = subprocess.run([sys.executable, "-c", LIGHT], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "cdrloa build-fmu: error: " in result.stderr


def test_every_exit_2_error_is_named_by_its_defining_module():
    """_bad_input_errors looks the classes up in the modules already imported, which is sound
    only when the table names the module that defines each class."""
    import importlib

    from cdrloa.cli import BAD_INPUT_ERRORS

    for module, name in BAD_INPUT_ERRORS:
        cls = getattr(importlib.import_module(module), name)
        assert cls.__module__ == module and issubclass(cls, Exception), (module, name)
