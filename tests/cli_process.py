"""``cdrloa`` as a child process, for the tests of what two processes or a kill do."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def cli(*args: str, env: dict | None = None, **kwargs) -> subprocess.Popen:
    """``python -m cdrloa.cli ARGS`` from the checkout, stdout and stderr piped as text."""
    return subprocess.Popen(
        [sys.executable, "-m", "cdrloa.cli", *args],
        cwd=REPO,
        env={**os.environ, **(env or {})},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kwargs,
    )
