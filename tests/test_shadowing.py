"""A checkout in a folder named ``cdrloa``, with Python started in its parent (issue 27 item
16): ``import cdrloa`` gives an empty namespace package; the CLI, the environment's entry point
and the pytest plugin then say what happened instead of failing on it ("cannot import name
'__version__'", "Namespace cdrloa not found")."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def _run(cwd: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, *args], cwd=cwd, capture_output=True, text=True, timeout=120
    )


@pytest.mark.parametrize(
    "args",
    [
        ("-m", "cdrloa.cli", "--version"),
        ("-c", "import cdrloa.env"),
        ("-c", "import cdrloa.testing.pytest_plugin"),
    ],
    ids=["cli", "env", "pytest-plugin"],
)
def test_a_checkout_named_cdrloa_run_from_its_parent_is_said_to_shadow(tmp_path, args):
    parent = tmp_path / "parent"
    parent.mkdir()
    (parent / "cdrloa").symlink_to(REPO, target_is_directory=True)  # the checkout, so named
    probe = _run(parent, "-c", "import cdrloa; print(getattr(cdrloa, '__file__', None))")
    if probe.stdout.strip() != "None":
        pytest.skip("the package is found before the folder here (not an editable install)")
    done = _run(parent, *args)
    assert done.returncode != 0, done.stdout
    assert f"`import cdrloa` found {parent / 'cdrloa'}, a folder without __init__.py" in (
        done.stderr
    )
    assert "cannot import name" not in done.stderr


def test_no_error_where_the_package_is_found(tmp_path):
    for cwd in (REPO, tmp_path):
        done = _run(cwd, "-m", "cdrloa.cli", "--version")
        assert done.returncode == 0 and done.stdout.startswith("cdrloa "), done.stderr
