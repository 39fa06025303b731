"""An FMU's extraction is capped (issue 27 item 11): an archive stating more than the limit
(e.g. a 2 GiB member) is refused naming the file, before anything is extracted."""

from __future__ import annotations

import tempfile
import zipfile
from pathlib import Path

import pytest

from cdrloa.fmi import extraction
from cdrloa.fmi.builder import ensure_fmu
from cdrloa.fmi.errors import FMUFileError
from cdrloa.fmi.fmu import FMU


def _extractions() -> set[Path]:
    return set(Path(tempfile.gettempdir()).glob("cdrloa-fmu-*"))


def test_an_fmu_unpacking_past_the_limit_is_refused_naming_it(tmp_path, monkeypatch):
    bloated = tmp_path / "Bloated.fmu"
    with zipfile.ZipFile(ensure_fmu()) as src, zipfile.ZipFile(bloated, "w") as dst:
        for member in src.infolist():
            dst.writestr(member, src.read(member))
        # 64 KiB of zeros, deflated to a few hundred bytes: a bomb in miniature
        dst.writestr("resources/padding.bin", b"\0" * 65536, zipfile.ZIP_DEFLATED)
    monkeypatch.setattr(extraction, "MAX_EXTRACTED_BYTES", 60_000)
    monkeypatch.delenv("CDRLOA_FMU_MAX_BYTES", raising=False)
    before = _extractions()
    with pytest.raises(FMUFileError, match=r"Bloated\.fmu: unpacks to \d+ bytes, more than"):
        FMU(bloated)
    assert _extractions() <= before  # nothing extracted
    monkeypatch.setenv("CDRLOA_FMU_MAX_BYTES", str(10**9))  # the override
    with FMU(bloated) as fmu:
        assert "x" in fmu.variables


def test_the_default_limit_leaves_real_fmus_alone():
    assert extraction.MAX_EXTRACTED_BYTES >= 64 * 1024 * 1024
    with FMU(ensure_fmu()) as fmu:
        assert "x" in fmu.variables
