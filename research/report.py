"""Writes one study's section of research/RESULTS.md, leaving the other sections as they are
(the same mechanism as benchmarks/report.py, which writes BENCHMARKS.md)."""

from __future__ import annotations

import os
import platform
import re
from datetime import UTC, datetime
from pathlib import Path

from cdrloa.util.atomic import write_text_atomic

RESULTS_MD = Path(__file__).resolve().parent / "RESULTS.md"
HEADER = (
    "# Research results\n\n"
    "Every section here is printed by a script in `research/` and written into this file by\n"
    "that script. Rerun with the command shown in each section; `research/README.md` says what\n"
    "each study is for.\n"
)


def machine() -> str:
    return f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"


def update_section(name: str, body: str) -> None:
    begin, end = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
    stamp = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    block = f"{begin}\n{body.rstrip()}\n\n_Measured {stamp} on {machine()}._\n{end}"
    text = RESULTS_MD.read_text() if RESULTS_MD.exists() else HEADER
    pattern = re.compile(re.escape(begin) + ".*?" + re.escape(end), re.S)
    text = pattern.sub(lambda _: block, text) if pattern.search(text) else f"{text}\n{block}\n"
    write_text_atomic(RESULTS_MD, text)  # temp + fsync + replace + folder fsync
