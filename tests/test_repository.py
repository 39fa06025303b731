"""What the repository commits: no text file over 1 MB (long logs are committed compressed) and
tests that read no research output (they use the small runs under tests/data/)."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
MAX_TEXT_BYTES = 1_000_000


def _committed() -> list[Path]:
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout")
    out = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True)
    return [REPO / name for name in out.stdout.decode().split("\0") if name]


def _is_text(path: Path) -> bool:
    with path.open("rb") as f:
        return b"\0" not in f.read(8192)


def test_no_committed_text_file_exceeds_1_mb():
    big = [
        f"{p.relative_to(REPO)} ({p.stat().st_size} B)"
        for p in _committed()
        if p.is_file() and p.stat().st_size > MAX_TEXT_BYTES and _is_text(p)
    ]
    assert big == [], "commit long logs compressed (gzip -9 -n FILE): " + ", ".join(big)


def test_training_logs_are_committed_compressed():
    plain = [str(p.relative_to(REPO)) for p in _committed() if p.name == "metrics.csv"]
    assert plain == [], "commit metrics.csv as metrics.csv.gz: " + ", ".join(plain)


def test_the_tests_read_no_research_output():
    """research/ holds studies and their outputs; the tests have their own runs."""
    pattern = re.compile(r"""research["'/]|["']research["']""")
    offending = [
        f"{p.name}:{n}"
        for p in sorted((REPO / "tests").rglob("*.py"))
        if p.name != Path(__file__).name
        for n, line in enumerate(p.read_text(encoding="utf-8").splitlines(), start=1)
        if pattern.search(line)
    ]
    assert offending == []
