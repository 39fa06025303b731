"""The README's own walk-through: every command and Python snippet it shows runs as written
(issue: README commands that no longer work), and every file it links to exists.

``make demo`` and ``make test`` are run by CI itself (``.ci/run``); here the ``cdrloa``
commands run in a scratch folder that sees the checkout's ``policies/`` as the README's user
does from the repository root."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")
MAKE_TARGETS_RUN_BY_CI = {"make demo", "make test"}


def blocks(text: str, language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", text, flags=re.S)


def shell_commands(text: str) -> list[str]:
    """The commands of the ``sh`` blocks: continuation lines joined, comments dropped."""
    commands = []
    for block in blocks(text, "sh"):
        for command in block.replace("\\\n", " ").splitlines():
            command = command.split("  #", 1)[0].strip()
            if command and not command.startswith("#"):
                commands.append(re.sub(r"\s+", " ", command))
    return commands


def test_the_walkthrough_is_found():
    commands = shell_commands(README)
    assert MAKE_TARGETS_RUN_BY_CI <= set(commands)
    assert any(c.startswith("cdrloa validate ") for c in commands)
    assert blocks(README, "python")


def test_readme_is_short_and_links_resolve():
    assert len(README.splitlines()) <= 200
    links = re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", README)
    assert links
    missing = [link for link in links if "://" not in link and not (ROOT / link).exists()]
    assert not missing, f"README links to missing files: {missing}"


@pytest.mark.slow
def test_every_readme_command_runs_as_written(tmp_path):
    (tmp_path / "policies").symlink_to(ROOT / "policies")
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    for command in shell_commands(README):
        if command in MAKE_TARGETS_RUN_BY_CI:
            continue
        if command.startswith("make "):
            command = f"make -C {ROOT} {command[5:]}"
        done = subprocess.run(
            command, shell=True, cwd=tmp_path, env=env, capture_output=True, text=True
        )
        assert done.returncode == 0, f"{command}\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}"
    for snippet in blocks(README, "python"):
        done = subprocess.run(
            [sys.executable, "-c", snippet], cwd=tmp_path, env=env, capture_output=True, text=True
        )
        assert done.returncode == 0, f"{snippet}\n{done.stderr[-2000:]}"
