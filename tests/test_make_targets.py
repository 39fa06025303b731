"""make test's gate leaves out the tests marked timing (issue 27 item 18): they assert how a
loaded machine schedules processes, which a shared 2-core machine does not promise."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def _recipe(target: str) -> str:
    text = (REPO / "Makefile").read_text()
    match = re.search(rf"^{re.escape(target)}:.*\n((?:\t.*\n)+)", text, re.MULTILINE)
    assert match, target
    return match.group(1)


def test_make_test_and_test_fast_skip_timing_tests_and_test_timing_runs_them():
    assert '-m "not timing"' in _recipe("test")
    assert '-m "not slow and not timing"' in _recipe("test-fast")
    assert "-m timing" in _recipe("test-timing")
    markers = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"][
        "markers"
    ]
    assert any(m.startswith("timing:") for m in markers)
