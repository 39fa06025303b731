"""``export.json`` and the export's ``README.md`` carry the embedded kit's figures of the
exported C (flash, RAM, worst stack, instructions per step on the emulated Cortex-M4F), or say
why they were not measured: without the embedded toolchain, "not measured: run make
embedded-toolchain"; without C, that none was generated."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from cdrloa.export import export
from cdrloa.export.kit_figures import NOT_MEASURED, kit_figures

RUN = Path(__file__).resolve().parent / "data" / "runs" / "paper"
TOOLS = ("make", "arm-none-eabi-gcc", "arm-none-eabi-objdump", "qemu-system-arm")
MISSING = [t for t in TOOLS if shutil.which(t) is None]


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    return export(RUN, tmp_path_factory.mktemp("figures"), fmu_versions=())


@pytest.mark.skipif(bool(MISSING), reason=f"{MISSING} not found: make embedded-toolchain")
def test_export_json_and_readme_carry_the_kit_figures(exported):
    manifest = json.loads((exported.out_dir / "export.json").read_text())
    figures = manifest["embedded"]
    assert figures == exported.kit and figures["measured"] is True
    assert figures["policy_flash"] == figures["network_flash"] + figures["runtime_flash"] > 0
    assert 0 < figures["policy_stack"] <= figures["program_stack"] < figures["stack_reserved"]
    assert figures["image_ram"] > 0 and figures["state_bytes"] == 184  # paper mode
    ins = figures["instructions"]
    assert ins["steps"] == 200 and 1000 < ins["min"] <= ins["median"] <= ins["max"]
    assert "not cycles" in ins["source"]
    assert figures["estimate_ms_per_step"]["median"] == pytest.approx(ins["median"] / 168e3)
    readme = (exported.out_dir / "README.md").read_text()
    assert "cdrloa.policy/2" in readme
    for text in (
        f"{figures['policy_flash']} B",
        f"{figures['policy_stack']} B",
        f"{ins['min']} / {ins['median']:g} / {ins['max']}",
        "ESTIMATE",
    ):
        assert text in readme, text
    assert "README.md" in manifest["files"]


def test_without_the_toolchain_the_figures_are_not_measured(exported, monkeypatch, tmp_path):
    monkeypatch.setenv("PATH", str(tmp_path))  # an empty PATH: no make, no cross compiler
    figures = kit_figures(exported.c.directory, exported.metadata)
    assert figures["measured"] is False
    assert figures["reason"].startswith(NOT_MEASURED), figures
    assert NOT_MEASURED == "not measured: run make embedded-toolchain"


def test_an_export_without_c_says_so(tmp_path):
    result = export(RUN, tmp_path, c_code=False, fmu_versions=())
    manifest = json.loads((tmp_path / "export.json").read_text())
    assert result.kit is None
    assert manifest["embedded"] == {"measured": False, "reason": "no C generated (--no-c)"}
    assert "No C generated" in (tmp_path / "README.md").read_text()
