"""Packaging and first contact: what a wheel ships, where an installed cdrloa builds its FMU,
and what the light entry points (the CLI, the config, ``import cdrloa``) import.

The wheel tests build the wheel from a copy of the checkout (so the build writes nothing into
the working tree) and run it unpacked, from a folder outside the checkout, as an installed
package would run. ``.ci/wheel_test.sh`` does the same with a real install in a fresh venv."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

from cdrloa.fmi import builder as fmu_builder
from cdrloa.fmi.builder import VESSEL, BuildOptions, default_fmu_path, ensure_fmu

REPO = Path(__file__).resolve().parents[1]
# what building the wheel reads from the checkout (the package, its metadata, the data folders)
BUILD_INPUTS = (
    "pyproject.toml",
    "setup.py",
    "MANIFEST.in",
    "README.md",
    "LICENSE",
    "cdrloa",
    "fmu_build",
    "export/runtime",
    "modelica",
)
IGNORE = shutil.ignore_patterns("__pycache__", "*.pyc", "*.so", "*.o", "_data")


def _run(cmd: list[str], **kwargs) -> subprocess.CompletedProcess:
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=600, **kwargs)
    assert result.returncode == 0, f"{cmd} failed:\n{result.stdout}\n{result.stderr}"
    return result


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The wheel, built from a copy of the checkout as pip builds it (an isolated build env with
    the setuptools that pyproject.toml asks for: the venv's own may be older)."""
    src = tmp_path_factory.mktemp("src")
    for name in BUILD_INPUTS:
        path = REPO / name
        if path.is_dir():
            shutil.copytree(path, src / name, ignore=IGNORE)
        elif path.is_file():
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(path, src / name)
    dist = tmp_path_factory.mktemp("dist")
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(dist), str(src)])
    (built,) = dist.glob("cdrloa-*.whl")
    return built


@pytest.fixture(scope="module")
def site(wheel, tmp_path_factory) -> Path:
    """The wheel unpacked as into site-packages."""
    target = tmp_path_factory.mktemp("site")
    with zipfile.ZipFile(wheel) as zf:
        zf.extractall(target)
    return target


def _installed_python(site: Path, tmp_path: Path, code: str) -> subprocess.CompletedProcess:
    """``code`` run against the unpacked wheel from a folder outside the checkout, with its own
    user cache. PYTHONPATH comes before the checkout's editable-install finder."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("CDRLOA_")}
    env.update(PYTHONPATH=str(site), XDG_CACHE_HOME=str(tmp_path / "cache"))
    work = tmp_path / "work"
    work.mkdir(exist_ok=True)
    return _run([sys.executable, "-c", code], cwd=work, env=env)


# checkout folder -> where the wheel has it
PACKAGED = {
    "fmu_build": "cdrloa/_data/fmu_build",
    "export/runtime": "cdrloa/_data/runtime",
    "modelica": "cdrloa/_data/modelica",
}


def test_the_wheel_ships_the_c_sources_the_runtime_and_the_modelica_package(wheel):
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
        (metadata,) = [n for n in names if n.endswith(".dist-info/METADATA")]
        meta = zf.read(metadata).decode()
    for folder, packaged in PACKAGED.items():
        files = [p for p in (REPO / folder).rglob("*") if p.is_file() and ".pyc" not in p.name]
        assert files
        for path in files:
            name = f"{packaged}/{path.relative_to(REPO / folder).as_posix()}"
            assert name in names, f"{path.relative_to(REPO)} is not in the wheel as {name}"
    assert "cdrloa/policy/schema/policy-metadata.schema.json" in names  # the policy contract
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)
    assert "Requires-Python: >=3.11" in meta
    assert "License-Expression: MIT" in meta
    # TOML is read by the standard library's tomllib (Python >= 3.11): no tomli; tomli-w writes it
    required = re.findall(r"^Requires-Dist: ([A-Za-z0-9_.-]+)", meta, re.M)
    assert "tomli" not in required and "tomli-w" in required


INSTALLED_ENV = """
import json, logging, sys
logging.basicConfig(level=logging.INFO, stream=sys.stdout, format="LOG %(name)s %(message)s")
import gymnasium as gym
import cdrloa
from cdrloa.util import resources
from cdrloa.export import c_code
env = gym.make(cdrloa.ENV_ID)
obs, _ = env.reset(seed=0)
obs, reward, terminated, truncated, info = env.step(0)
print(json.dumps({
    "package": cdrloa.__file__, "fmu": str(env.unwrapped.plant.fmu_path),
    "in_checkout": resources.in_checkout(), "runtime": str(c_code.RUNTIME_DIR),
    "modelica": str(resources.resource_dir("modelica")), "shape": list(obs.shape),
}))
"""


@pytest.mark.slow  # two fresh interpreters, one FMU build (~5 s)
def test_an_installed_wheel_builds_its_fmu_once_into_the_user_cache(site, tmp_path):
    first = _installed_python(site, tmp_path, INSTALLED_ENV).stdout.splitlines()
    facts = json.loads(first[-1])
    assert Path(facts["package"]).is_relative_to(site) and not facts["in_checkout"]
    assert Path(facts["fmu"]).is_relative_to(tmp_path / "cache" / "cdrloa")
    assert facts["shape"] == [4, 9]
    assert (Path(facts["runtime"]) / "cdrloa_policy.c").is_file()
    assert Path(facts["runtime"]).is_relative_to(site)
    assert (Path(facts["modelica"]) / "CDRLOA" / "package.mo").is_file()
    built = [line for line in first if line.startswith("LOG cdrloa.fmi.builder building")]
    assert len(built) == 1 and facts["fmu"] in built[0]
    again = _installed_python(site, tmp_path, INSTALLED_ENV).stdout.splitlines()
    assert json.loads(again[-1])["fmu"] == facts["fmu"]  # the cached build, not a new one
    assert not [line for line in again if line.startswith("LOG cdrloa.fmi.builder building")]


# --- the FMU cache outside a checkout ------------------------------------------------------------


@pytest.fixture
def installed(monkeypatch, tmp_path) -> Path:
    """fmu_builder as it behaves outside a checkout, its sources a copy of fmu_build/."""
    from cdrloa.util import resources

    sources = tmp_path / "data" / "fmu_build"
    shutil.copytree(REPO / "fmu_build", sources, ignore=IGNORE)
    monkeypatch.setattr(resources, "in_checkout", lambda: False)
    monkeypatch.setattr(fmu_builder, "DEFAULT_SOURCE_DIR", sources)
    monkeypatch.delenv("CDRLOA_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    return sources


def test_the_cache_is_keyed_by_the_sources(installed, tmp_path):
    path = default_fmu_path()
    assert path.is_relative_to(tmp_path / "xdg" / "cdrloa" / "fmu") and path.name == "Vessel.fmu"
    assert default_fmu_path(3).name == "Vessel3.fmu" and default_fmu_path(3) != path
    assert default_fmu_path() == path  # stable
    with (installed / "vessel" / "vessel.c").open("a") as f:
        f.write("\n/* an edit */\n")
    assert default_fmu_path() != path


def test_cdrloa_cache_dir_overrides_xdg(installed, tmp_path, monkeypatch):
    monkeypatch.setenv("CDRLOA_CACHE_DIR", str(tmp_path / "mine"))
    assert default_fmu_path().is_relative_to(tmp_path / "mine" / "fmu")
    monkeypatch.delenv("CDRLOA_CACHE_DIR")
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_fmu_path().is_relative_to(tmp_path / "home" / ".cache" / "cdrloa" / "fmu")


def test_ensure_fmu_without_sources_names_the_folder(installed, monkeypatch, tmp_path):
    missing = tmp_path / "nowhere"
    monkeypatch.setattr(fmu_builder, "DEFAULT_SOURCE_DIR", missing)
    with pytest.raises(fmu_builder.BuildError, match=f"C sources .* not found in {missing}"):
        ensure_fmu()


def test_the_checkout_uses_its_own_folders():
    from cdrloa.util import resources

    assert resources.in_checkout()
    assert resources.resource_dir("fmu_build") == REPO / "fmu_build"
    assert resources.resource_dir("runtime") == REPO / "export" / "runtime"
    assert resources.resource_dir("modelica") == REPO / "modelica"
    assert fmu_builder.DEFAULT_SOURCE_DIR == REPO / "fmu_build"
    assert BuildOptions().source_dir == REPO / "fmu_build"
    assert default_fmu_path() == REPO / "build" / VESSEL.default_output
    with pytest.raises(KeyError, match="no_such"):
        resources.resource_dir("no_such")


# --- metadata that must agree ------------------------------------------------------------------


def test_python_floor_and_license_agree():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert project["project"]["requires-python"] == ">=3.11"
    assert project["tool"]["ruff"]["target-version"] == "py311"
    assert project["project"]["license"] == "MIT"
    assert project["project"]["license-files"] == ["LICENSE"]
    names = [re.match(r"[A-Za-z0-9_.-]+", d).group(0) for d in project["project"]["dependencies"]]
    assert "tomli" not in names  # tomllib reads TOML; tomli-w (a writer) is a dependency
    assert "Copyright (c) 2026 CDRLOA authors" in (REPO / "LICENSE").read_text()
    assert "slow" in " ".join(project["tool"]["pytest"]["ini_options"]["markers"])


# --- light entry points: what they import ------------------------------------------------------


def _modules_after(code: str) -> set[str]:
    probe = f"{code}\nimport json, sys\nprint(json.dumps(sorted(sys.modules)))"
    out = _run([sys.executable, "-c", probe], cwd=REPO).stdout
    return set(json.loads(out.splitlines()[-1]))


@pytest.mark.parametrize(
    "code",
    [
        "import cdrloa.cli; cdrloa.cli.build_parser()",
        "import cdrloa.training.presets; cdrloa.training.presets.preset('paper').dqn_config()",
        "import cdrloa.agent; cdrloa.agent.DQNConfig()",
    ],
)
def test_the_cli_and_the_config_do_not_import_torch(code):
    assert "torch" not in _modules_after(code)


def test_dqn_config_is_one_class_wherever_it_is_imported_from():
    from cdrloa.agent import DQNConfig
    from cdrloa.agent.config import DQNConfig as from_config
    from cdrloa.agent.dqn import DQNConfig as from_dqn

    assert DQNConfig is from_config is from_dqn


def test_import_cdrloa_is_light_and_the_env_id_still_works():
    modules = _modules_after("import cdrloa")
    assert not {"gymnasium", "numpy", "torch"} & modules
    for code in (
        "import cdrloa, gymnasium as gym; assert cdrloa.ENV_ID in gym.registry",
        "import gymnasium as gym, cdrloa; assert cdrloa.ENV_ID in gym.registry",
        "import cdrloa\nfrom gymnasium.envs.registration import registry\n"
        "assert 'cdrloa/VesselAvoid-v0' in registry",
        "import cdrloa, gymnasium.envs.registration as r; import gymnasium as gym\n"
        "assert gym.spec(cdrloa.ENV_ID).entry_point == 'cdrloa.env:VesselAvoidEnv'",
    ):
        _run([sys.executable, "-c", code], cwd=REPO)
