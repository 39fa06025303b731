"""The exit-status contract (issue 27 item 9), table-driven: bad input to a subcommand exits 2
with one line on stderr, ``cdrloa <command>: error: ...``, naming the option or the file; no
traceback, nothing written. (validate's own cases are in tests/test_validate.py.)"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from cdrloa.cli import main

RUNS = Path(__file__).resolve().parent / "data" / "runs"
GAIN_DIR = Path(__file__).resolve().parent / "data" / "fmu_models" / "gain"


@pytest.fixture(scope="module")
def gain_fmu(tmp_path_factory) -> Path:
    """An FMU that is not a vessel (y = k * u), standing in for a Controller.fmu given as one."""
    from cdrloa.fmi.builder import BuildOptions, ModelSpec, build_fmu

    generated = tmp_path_factory.mktemp("generated")
    (generated / "gain_law.c").write_text(
        '#include "gain.h"\n\ndouble gain_law(double k, double u) { return k * u; }\n'
    )
    spec = ModelSpec(
        identifier="Gain",
        sources=("gain_binding.c", "gain_law.c"),
        headers=("gain.h",),
        folder=GAIN_DIR,
    )
    spec = dataclasses.replace(spec, extra_dirs=(generated,))
    return build_fmu(tmp_path_factory.mktemp("gain") / "Gain.fmu", BuildOptions(2), spec)


def _cases(tmp: Path, gain: Path):
    a_file = tmp / "a-file"
    a_file.write_text("not a folder\n")
    paper = str(RUNS / "paper")
    edited = tmp / "edited-run"
    edited.mkdir()
    for name in ("config.toml", "policy.pt"):
        (edited / name).write_bytes((RUNS / "paper" / name).read_bytes())
    sweep_file = tmp / "sweep.toml"
    sweep_file.write_text('base = "smoke"\nseeds = 1\nepisodes = 2\nagent.lr = [1e-3]\n')
    far = tmp / "far.json"
    far.write_text('{"start": {"x": 2e6, "y": 0}, "goal": {"x": 9, "y": 9}}')
    far_config = tmp / "far.toml"
    far_config.write_text(f'name = "far"\nepisodes = 1\n[env]\nscenario = "{far}"\n')
    config = edited / "config.toml"
    config.write_text(config.read_text().replace('obs_mode = "paper"', 'obs_mode = "bogus"'))
    return {
        "export a run with obs_mode edited": (
            ["export", str(edited), "--out", str(tmp / "e"), "--no-c"],
            f"{config}: ",
        ),
        "export --out FILE/x": (
            ["export", paper, "--out", str(a_file / "x"), "--no-c"],
            f"--out {a_file / 'x'}: {a_file} is a file, not a directory",
        ),
        "export --out FILE": (
            ["export", paper, "--out", str(a_file), "--no-c"],
            f"--out {a_file}: exists and is not a directory",
        ),
        "export --sanitize --no-c": (
            ["export", paper, "--out", str(tmp / "e"), "--no-c", "--sanitize"],
            "--sanitize builds FMUs from the generated C",
        ),
        "export a missing run": (
            ["export", str(tmp / "no-run"), "--out", str(tmp / "e")],
            str(tmp / "no-run"),
        ),
        "build-fmu --out FILE/x": (
            ["build-fmu", "--out", str(a_file / "Vessel.fmu")],
            f"--out {a_file / 'Vessel.fmu'}: {a_file} is a file, not a directory",
        ),
        "build-fmu --out DIR": (
            ["build-fmu", "--out", str(tmp)],
            f"--out {tmp}: is a directory",
        ),
        "demo --fmu missing": (
            ["demo", "--fmu", str(tmp / "V.fmu"), "--episodes", "0"],
            f"--fmu {tmp / 'V.fmu'}: no such vessel FMU",
        ),
        "demo --fmu Gain.fmu (not a vessel)": (
            ["demo", "--fmu", str(gain), "--episodes", "0"],
            f"{gain} is not a vessel FMU",
        ),
        "demo --step 0": (
            ["demo", "--step", "0", "--episodes", "0"],
            "--step = 0.0 must be positive",
        ),
        "demo --episodes -1": (
            ["demo", "--episodes", "-1"],
            "--episodes = -1 must be >= 0",
        ),
        "train a scenario out of range (no run folder left)": (
            ["train", "--config", str(far_config), "--out", str(tmp / "t")],
            f"{far}: start.x = 2000000.0 is outside",
        ),
        "train --config missing": (
            ["train", "--config", str(tmp / "none.toml"), "--out", str(tmp / "t"), "--quiet"],
            str(tmp / "none.toml"),
        ),
        "sweep missing file": (
            ["sweep", str(tmp / "none.toml"), "--out", str(tmp / "s"), "--quiet"],
            str(tmp / "none.toml"),
        ),
        "sweep --workers 0": (
            ["sweep", str(sweep_file), "--out", str(tmp / "s"), "--workers", "0", "--quiet"],
            "--workers = 0 must be a positive integer",
        ),
        "reproduce --calm-episodes -1": (
            ["reproduce", "--out", str(tmp / "r"), "--calm-episodes", "-1", "--quiet"],
            "--calm-episodes = -1 must be at least 1",
        ),
        "reproduce --disturbed-episodes 0": (
            ["reproduce", "--out", str(tmp / "r"), "--disturbed-episodes", "0", "--quiet"],
            "--disturbed-episodes = 0 must be at least 1",
        ),
        "reproduce --seeds 0": (
            ["reproduce", "--out", str(tmp / "r"), "--seeds", "0", "--quiet"],
            "seeds",
        ),
    }


CASES = [
    "export a run with obs_mode edited",
    "export --out FILE/x",
    "export --out FILE",
    "export --sanitize --no-c",
    "export a missing run",
    "build-fmu --out FILE/x",
    "build-fmu --out DIR",
    "demo --fmu missing",
    "demo --fmu Gain.fmu (not a vessel)",
    "demo --step 0",
    "demo --episodes -1",
    "train --config missing",
    "train a scenario out of range (no run folder left)",
    "sweep missing file",
    "reproduce --seeds 0",
    "sweep --workers 0",
    "reproduce --calm-episodes -1",
    "reproduce --disturbed-episodes 0",
]


@pytest.mark.parametrize("case", CASES)
def test_bad_input_exits_2_with_one_line_naming_it(case, tmp_path, gain_fmu, capsys):
    argv, named = _cases(tmp_path, gain_fmu)[case]
    before = sorted(p.name for p in tmp_path.iterdir())
    capsys.readouterr()  # what building the fixtures printed
    assert main(argv) == 2, capsys.readouterr()
    err = capsys.readouterr().err
    assert err.startswith(f"cdrloa {argv[0]}: error: ") and err.count("\n") == 1, err
    assert named in err, err
    assert "Traceback" not in err and "[Errno" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written


def test_plant_names_the_file_that_is_not_a_vessel(gain_fmu):
    from cdrloa.fmi.errors import FMUFileError
    from cdrloa.plant.vessel import Plant

    with pytest.raises(FMUFileError, match=r"Gain\.fmu is not a vessel FMU: it needs outputs x"):
        Plant(gain_fmu, parameters={"disturbance_gain": 0.0})


@pytest.mark.slow
def test_resume_with_changed_settings_exits_2_naming_the_run(tmp_path, capsys):
    out = tmp_path / "run"
    assert (
        main(["train", "--preset", "smoke", "--episodes", "2", "--out", str(out), "--quiet"]) == 0
    )
    capsys.readouterr()
    argv = ["train", "--preset", "smoke", "--seed", "7", "--out", str(out), "--resume", "--quiet"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("cdrloa train: error: ") and err.count("\n") == 1, err
    assert str(out) in err and "Traceback" not in err
