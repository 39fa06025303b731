"""Named extras (issue 27 item 17): what a command needs beyond the core is a named extra with
the pins constraints.txt holds, and the command's error names that extra."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def _extras() -> dict[str, list[str]]:
    return tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]


def _constraints() -> dict[str, str]:
    pins = {}
    for line in (REPO / "constraints.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        if "==" in line:
            name, version = line.split("==", 1)
            pins[re.sub(r"[-_.]+", "-", name).lower()] = version.strip()
    return pins


def _requirement(spec: str) -> tuple[str, str | None]:
    name = re.split(r"[\[<>=!~ ;]", spec, maxsplit=1)[0]
    pin = spec.split("==", 1)[1].strip() if "==" in spec else None
    return re.sub(r"[-_.]+", "-", name).lower(), pin


def test_cosim_testing_and_sb3_are_named_extras():
    extras = _extras()
    names = {key: {_requirement(s)[0] for s in specs} for key, specs in extras.items()}
    assert "libcosimpy" in names["cosim"]
    assert "pytest" in names["testing"]
    assert "stable-baselines3" in names["sb3"]
    # dev still has them all, for make install
    assert {"libcosimpy", "pytest", "stable-baselines3"} <= names["dev"]


def test_every_pin_in_an_extra_agrees_with_constraints_txt():
    pins = _constraints()
    for key, specs in _extras().items():
        for spec in specs:
            name, pin = _requirement(spec)
            if pin is not None:
                assert pins.get(name) == pin, (key, spec, pins.get(name))
    assert _requirement(next(s for s in _extras()["cosim"] if "libcosimpy" in s))[1] is not None


def test_a_missing_libcosimpy_names_the_extra(monkeypatch, tmp_path):
    import sys

    import pytest

    from cdrloa.cosim.ssp import SSPError, run_ssp_libcosim

    for name in [m for m in sys.modules if m.startswith("libcosimpy")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "libcosimpy", None)  # import fails
    with pytest.raises(SSPError, match=r"pip install 'cdrloa\[cosim\]'"):
        run_ssp_libcosim(tmp_path / "system.ssp")
