"""`cdrloa build-fmu`: builds from this checkout, fails clearly, never leaves a broken FMU."""

from __future__ import annotations

import shutil

import pytest
from fmpy import read_model_description

from cdrloa.cli import main
from cdrloa.fmi.builder import DEFAULT_SOURCE_DIR, BuildError, BuildOptions, build_fmu


def test_cli_builds_fmi3(tmp_path, capsys):
    out = tmp_path / "sub" / "V3.fmu"
    assert main(["build-fmu", "--fmi", "3", "--out", str(out)]) == 0
    assert read_model_description(str(out)).fmiVersion == "3.0"
    assert str(out) in capsys.readouterr().out


def test_no_compiler_is_a_clear_error(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("CC", "no-such-cc")
    monkeypatch.setenv("PATH", str(tmp_path))
    assert main(["build-fmu", "--out", str(tmp_path / "V.fmu")]) == 1
    err = capsys.readouterr().err
    assert "no C compiler found" in err and "no-such-cc" in err
    assert not (tmp_path / "V.fmu").exists()


def test_failed_build_keeps_the_previous_fmu(tmp_path):
    out = build_fmu(tmp_path / "V.fmu")
    before = out.read_bytes()
    broken = tmp_path / "fmu_build"
    shutil.copytree(DEFAULT_SOURCE_DIR, broken)
    (broken / "vessel" / "vessel.c").write_text("this is not C\n")
    with pytest.raises(BuildError, match="compiling"):
        build_fmu(out, BuildOptions(source_dir=broken))
    assert out.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".partial")] == []


def test_missing_source_file_is_named(tmp_path):
    broken = tmp_path / "fmu_build"
    shutil.copytree(DEFAULT_SOURCE_DIR, broken)
    (broken / "glue" / "glue.c").unlink()
    with pytest.raises(BuildError, match="glue.c not found"):
        build_fmu(tmp_path / "V.fmu", BuildOptions(source_dir=broken))


def test_unknown_fmi_version():
    with pytest.raises(BuildError, match="fmi_version must be 2 or 3"):
        build_fmu("x.fmu", BuildOptions(fmi_version=4))
