"""Reruns the error-contract and random-call-sequence tests (and the gain model's stepping
tests) against FMUs built with AddressSanitizer + UndefinedBehaviorSanitizer, in a child
Python with the ASan runtime preloaded, and requires a clean run with no sanitizer report.

That the run can see a heap error in instance memory, for FMI 2 as for FMI 3, is shown on a
deliberately broken variant built from a patched copy of the sources (never the real ones)."""

from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

import pytest
from test_multi_model import GAIN, LAW_C

from cdrloa.fmi.builder import DEFAULT_SOURCE_DIR, BuildOptions, build_fmu, find_compiler

TESTS = Path(__file__).parent
REPORT_MARKERS = ("ERROR: AddressSanitizer", "runtime error:", "ERROR: LeakSanitizer")


def asan_runtime() -> str:
    path = subprocess.run(
        [find_compiler(), "-print-file-name=libasan.so"], capture_output=True, text=True
    ).stdout.strip()
    if not os.path.isabs(path) or not os.path.exists(path):
        pytest.fail(f"the C compiler has no AddressSanitizer runtime (got {path!r})")
    return path


# the glue paths only a second model takes: calculated outputs, time not at value reference 0
GAIN_TESTS = [
    f"{TESTS / 'test_multi_model.py'}::{name}"
    for name in (
        "test_raw_steps_compute_y_and_report_time",
        "test_calculated_output_is_never_settable",
        "test_fmpy_simulation_gives_k_times_u",
    )
]


@pytest.fixture(scope="module")
def sanitized_fmus(tmp_path_factory):
    out = tmp_path_factory.mktemp("asan")
    return {v: build_fmu(out / f"Vessel{v}.fmu", BuildOptions(v, sanitize=True)) for v in (2, 3)}


@pytest.fixture(scope="module")
def sanitized_gain_fmus(tmp_path_factory):
    out = tmp_path_factory.mktemp("asan-gain")
    (out / "gain_law.c").write_text(LAW_C)
    spec = dataclasses.replace(GAIN, extra_dirs=(out,))
    return {
        v: build_fmu(out / f"Gain{v}.fmu", BuildOptions(v, sanitize=True), spec) for v in (2, 3)
    }


def test_sanitized_build_is_instrumented(sanitized_fmus):
    with zipfile.ZipFile(sanitized_fmus[2]) as z:
        binary = z.read("binaries/linux64/Vessel.so")
    assert b"__asan_" in binary and b"__ubsan_" in binary


def run_under_asan(fmus: dict[int, Path], tests: list[str], gain_fmus: dict | None = None):
    """pytest on ``tests`` in a child Python with the ASan runtime preloaded, the test suite
    pointed at ``fmus`` (and ``gain_fmus``); returns (exit code, stdout + stderr + reports).

    The sanitizers write their reports to files: pytest captures file descriptor 2 while a
    test runs, and a sanitizer that halts the process there takes the captured text with it."""
    logs = Path(tempfile.mkdtemp(prefix="cdrloa-asan-"))
    # the child's temporary folders (tests/fmi_raw.py's cdrloa-raw-*, extractions) go here and
    # are removed with it: a child a sanitizer halts cannot clean up after itself
    scratch = Path(tempfile.mkdtemp(prefix="cdrloa-asan-tmp-"))
    env = dict(
        os.environ,
        TMPDIR=str(scratch),
        LD_PRELOAD=asan_runtime(),
        # CPython itself is not leak-clean; leaks are covered by the RSS tests instead
        ASAN_OPTIONS=f"detect_leaks=0:abort_on_error=0:halt_on_error=1:log_path={logs}/asan",
        UBSAN_OPTIONS=f"halt_on_error=1:print_stacktrace=1:log_path={logs}/ubsan",
        CDRLOA_TEST_FMU2=str(fmus[2]),
        CDRLOA_TEST_FMU3=str(fmus[3]),
    )
    for version, path in (gain_fmus or {}).items():
        env[f"CDRLOA_TEST_GAIN_FMU{version}"] = str(path)
    result = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *tests],
        env=env,
        capture_output=True,
        text=True,
        cwd=TESTS.parent,
        timeout=600,
    )
    reports = "".join(p.read_text(errors="replace") for p in sorted(logs.iterdir()))
    shutil.rmtree(logs)
    shutil.rmtree(scratch, ignore_errors=True)
    return result.returncode, result.stdout + result.stderr + reports


@pytest.mark.slow
def test_error_contract_and_call_sequences_under_asan_ubsan(sanitized_fmus, sanitized_gain_fmus):
    tests = [
        str(TESTS / "test_error_contract.py"),
        str(TESTS / "test_call_sequences.py"),
        *GAIN_TESTS,
    ]
    returncode, output = run_under_asan(sanitized_fmus, tests, sanitized_gain_fmus)
    reports = [m for m in REPORT_MARKERS if m in output]
    assert not reports, output[-4000:]
    assert returncode == 0, output[-4000:]
    assert " passed" in output and "failed" not in output


# The glue of a deliberately broken variant reads the instance after freeing it. It exists
# only in a copy of fmu_build/ made by the fixture below, never in the real sources.
FREE_INSTANCE = "    free_fn(inst);\n}\n"
USE_AFTER_FREE = (
    "    free_fn(inst);\n"
    "    volatile double after_free = inst->time; /* deliberately broken: test only */\n"
    "    (void)after_free;\n"
    "}\n"
)


@pytest.fixture(scope="module")
def use_after_free_fmus(tmp_path_factory):
    """Sanitized FMUs whose fmiXFreeInstance touches instance memory after freeing it."""
    out = tmp_path_factory.mktemp("asan-broken")
    source_dir = out / "fmu_build"
    shutil.copytree(DEFAULT_SOURCE_DIR, source_dir)
    glue = source_dir / "glue" / "glue.c"
    text = glue.read_text()
    assert text.count(FREE_INSTANCE) == 1, "glue_free changed: update the broken variant"
    glue.write_text(text.replace(FREE_INSTANCE, USE_AFTER_FREE))
    return {
        v: build_fmu(out / f"Vessel{v}.fmu", BuildOptions(v, sanitize=True, source_dir=source_dir))
        for v in (2, 3)
    }


@pytest.mark.parametrize("version", [2, 3], ids=["fmi2", "fmi3"])
def test_asan_sees_instance_memory(sanitized_fmus, use_after_free_fmus, version):
    """The run above would catch a heap error in instance memory, for both FMI versions: the
    same child run on the broken variant reports the use after free in glue_free. (FMI 2
    instance memory comes through the importer's allocateMemory, which fmpy serves from libc
    directly, out of ASan's sight; sanitizer builds of the glue therefore allocate it
    themselves, see fmi2Functions.c.)"""
    fmus = {**sanitized_fmus, version: use_after_free_fmus[version]}
    test = f"{TESTS / 'test_error_contract.py'}::test_wrong_call_sequence[fmi{version}]"
    before = set(Path(tempfile.gettempdir()).glob("cdrloa-raw-*"))
    returncode, output = run_under_asan(fmus, [test])
    # the halted child's raw-FMU folder went with its scratch TMPDIR (issue 27 item 11)
    assert set(Path(tempfile.gettempdir()).glob("cdrloa-raw-*")) <= before
    assert "ERROR: AddressSanitizer: heap-use-after-free" in output, output[-4000:]
    assert "glue_free" in output and f"fmi{version}FreeInstance" in output, output[-4000:]
    assert returncode != 0
    # the same test on the real sanitized build is clean
    returncode, output = run_under_asan(sanitized_fmus, [test])
    assert returncode == 0 and not [m for m in REPORT_MARKERS if m in output], output[-4000:]
