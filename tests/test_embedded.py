"""The exported policy's C on its own: export/harness/main.c built by export/Makefile for the
host and for a Cortex-M4F run under QEMU (mps2-an386), on closed-loop episodes recorded with
onnxruntime and the Python observation pipeline in the loop.

(a) host: the harness prints exactly the recorded actions and the commands the env applied;
(b) the runtime and the network compile warning-free (-std=c99 -Wall -Wextra -Werror) for the
    host and for Cortex-M4F, in both observation modes;
(c) the cross-compiled image under QEMU takes the recorded actions (exit 0), a recording
    with one action altered makes it exit 1, and a too-small stack is refused at build time
    (or, with the check off, makes it exit 4; the exit codes: export/README.md);
(d) malformed harness input exits 2 naming the line.
Tests needing arm-none-eabi-gcc / newlib / qemu-system-arm skip unless they are installed
(`make embedded-toolchain` installs them; CI runs it).
"""

from __future__ import annotations

import dataclasses
import re
import shutil
import subprocess
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import cdrloa
from cdrloa.export import export
from cdrloa.export.recording import (
    Recording,
    episode_header,
    record_episodes,
    write_episodes_text,
)
from cdrloa.policy.onnx_policy import OnnxPolicy
from cdrloa.training.config import load_config

REPO = Path(__file__).resolve().parents[1]
KIT = REPO / "export"
RUNS_DIR = Path(__file__).resolve().parent / "data" / "runs"  # tests/data/make_fixtures.py
RUNS = {"paper": RUNS_DIR / "paper", "relative": RUNS_DIR / "relative"}
# recording name -> (policy, [(env settings over the run's config, seeds), ...]). The paper
# scenario and the FMU's disturbance are deterministic: the calm seeds repeat one episode (which
# checks the reset), so the disturbed set varies the gain and adds random layouts.
EPISODES = {
    "paper-calm": ("paper", [({"scenario": "paper", "disturbance": False}, [0, 1])]),
    "paper-disturbed": (
        "paper",
        [
            ({"scenario": "paper", "disturbance": True}, [0]),
            ({"scenario": "paper", "disturbance": 2.0}, [0]),
            ({"scenario": "random", "disturbance": True}, [1, 2]),
        ],
    ),
    "relative-random": ("relative", [({"scenario": "random"}, [10000, 10001, 10002, 10003])]),
}
WARN = ["-std=c99", "-Wall", "-Wextra", "-Werror"]
M4_ARCH = ["-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16"]
QEMU_BOARD = "-M mps2-an386 -nographic -semihosting-config enable=on,target=native"
QEMU = ["qemu-system-arm", *QEMU_BOARD.split(), "-kernel"]
QEMU_TIMEOUT = 60


def _missing_cross_tools() -> str | None:
    for tool in ("arm-none-eabi-gcc", "arm-none-eabi-size", "qemu-system-arm"):
        if shutil.which(tool) is None:
            return f"{tool} not found"
    specs = subprocess.run(
        ["arm-none-eabi-gcc", "-print-file-name=nano.specs"], capture_output=True, text=True
    ).stdout.strip()
    if not Path(specs).is_absolute():
        return "newlib for arm-none-eabi (nano.specs) not found"
    return None


MISSING = _missing_cross_tools()
needs_cross = pytest.mark.skipif(
    MISSING is not None,
    reason=f"{MISSING}; install the cross toolchain and QEMU with `make embedded-toolchain` "
    "(Debian/Ubuntu, as root)",
)


def _make(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["make", "--no-print-directory", "-C", str(KIT), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        stdin=subprocess.DEVNULL,
    )


def _built(result: subprocess.CompletedProcess) -> None:
    assert result.returncode == 0, f"make failed:\n{result.stdout}\n{result.stderr}"


def _merge(*recordings: Recording) -> Recording:
    merged = Recording(recordings[0].sensor_names)
    for rec in recordings:
        assert rec.sensor_names == merged.sensor_names
        for name in ("sensors", "observations", "actions", "taus"):
            getattr(merged, name).extend(getattr(rec, name))
    return merged


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> dict[str, Path]:
    """policy mode -> export directory (policy.onnx, c/) of the committed run."""
    base = tmp_path_factory.mktemp("export")
    return {mode: export(run, base / mode, fmu_versions=()).out_dir for mode, run in RUNS.items()}


@pytest.fixture(scope="module")
def recordings(exported) -> dict[str, Recording]:
    """Closed-loop episodes driven by onnxruntime on the exported policy.onnx."""
    out = {}
    for name, (mode, parts) in EPISODES.items():
        policy = OnnxPolicy(exported[mode] / "policy.onnx")
        pieces = []
        for overrides, seeds in parts:
            settings = {**load_config(RUNS[mode] / "config.toml").env, **overrides}
            env = gym.make(cdrloa.ENV_ID, **settings)
            try:
                pieces.append(record_episodes(env, policy, seeds))
            finally:
                env.close()
        out[name] = _merge(*pieces)
    return out


@pytest.fixture(scope="module")
def host_harness(exported, tmp_path_factory) -> dict[str, Path]:
    """policy mode -> host harness binary (make host)."""
    binaries = {}
    for mode, out in exported.items():
        build = tmp_path_factory.mktemp(f"build-host-{mode}")
        _built(_make("host", f"POLICY_DIR={out / 'c'}", f"BUILD_DIR={build}"))
        binaries[mode] = build / "host" / "harness"
    return binaries


def _harness_rows(stdout: str) -> tuple[np.ndarray, np.ndarray]:
    rows = [line.split() for line in stdout.splitlines()]
    assert all(len(row) == 3 for row in rows), stdout[:500]
    actions = np.array([int(row[0]) for row in rows], dtype=np.int64)
    taus = np.array([[float(row[1]), float(row[2])] for row in rows]).reshape(-1, 2)
    return actions, taus


# ---- (a) host parity ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(EPISODES))
def test_host_harness_reproduces_the_recorded_actions_and_commands(
    name, recordings, host_harness, tmp_path
):
    rec = recordings[name]
    mode = EPISODES[name][0]
    expected = np.concatenate(rec.actions)
    # the recording is a real test: several episodes, and the policy does not take one action
    assert len(rec.actions) >= 2 and len(np.unique(expected)) >= 2
    for i in range(1, len(rec.sensors)):  # calm: one episode repeated; else all different
        same = np.array_equal(rec.sensors[0], rec.sensors[i])
        assert same if name == "paper-calm" else not same
    text = write_episodes_text(rec, tmp_path / "episodes.txt")
    if name == "paper-calm":  # stdin
        with open(text) as stdin:
            run = subprocess.run(
                [host_harness[mode]], stdin=stdin, capture_output=True, text=True, timeout=60
            )
    else:
        run = subprocess.run([host_harness[mode], text], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    assert run.stderr == ""
    actions, taus = _harness_rows(run.stdout)
    assert len(actions) == rec.steps
    wrong = np.flatnonzero(actions != expected)
    assert wrong.size == 0, (
        f"{wrong.size} of {rec.steps} actions differ from onnxruntime's, first at step "
        f"{wrong[0]}: C {actions[wrong[0]]}, recorded {expected[wrong[0]]}"
    )
    np.testing.assert_array_equal(taus, np.concatenate(rec.taus))  # bit for bit


def test_host_harness_holds_the_commands_on_non_finite_sensors(host_harness, tmp_path):
    path = tmp_path / "nan.txt"
    good = "0.0 0.3 0.01 0.05 1.0 0.2 0.4"
    path.write_text(f"reset\n{good}\n0.0 nan 0 0 0 0 0\n{good}\n1 0 0 0 0 0 inf\nreset\n{good}\n")
    run = subprocess.run([host_harness["paper"], path], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    lines = run.stdout.splitlines()
    assert len(lines) == 5
    first = lines[0].split()
    assert int(first[0]) >= 0
    assert lines[1].split() == ["-1", *first[1:]]  # nothing changed
    assert int(lines[2].split()[0]) >= 0
    assert lines[3].split()[0] == "-1" and lines[3].split()[1:] == lines[2].split()[1:]
    assert lines[4] == lines[0]  # after `reset`: the same as the first step
    assert "line 3" in run.stderr and "line 5" in run.stderr


def test_host_harness_bench_reports_both_timings(host_harness, tmp_path, recordings):
    path = write_episodes_text(recordings["paper-calm"], tmp_path / "episodes.txt")
    run = subprocess.run(
        [host_harness["paper"], "--bench", "300", path], capture_output=True, text=True
    )
    assert run.returncode == 0, run.stderr
    timings = dict(line.split()[:2] for line in run.stdout.splitlines() if line.endswith(" ns"))
    assert set(timings) == {"cdrloa_policy_step", "cdrloa_policy_evaluate"}
    assert all(float(value) > 0 for value in timings.values())


# ---- (d) harness input errors ------------------------------------------------------------------

GOOD = "0.0 0.3 0.01 0.05 1.0 0.2 0.4"


@pytest.mark.parametrize(
    "text, line, message, steps_before",
    [
        (f"reset\n{GOOD}\n0.0 0.3 0.01 0.05 1.0 0.2\n", 3, "expected 7 sensor values", 1),
        (f"{GOOD} 0.5\n", 1, "found 8", 0),
        (f"reset\n{GOOD}\n0.0 0.3 abc 0.05 1.0 0.2 0.4\n", 3, "'abc' is not a number", 1),
        (f"reset\n{GOOD}\nreset\n{GOOD}\n{GOOD[:-3]} 1.5x\n", 5, "'1.5x' is not a number", 2),
        (f"reset\n{GOOD}\n\n{GOOD}\n", 3, "found 0", 1),
        ("reset\nrestart\n", 2, "'restart' is not a number", 0),
    ],
    ids=["too-few", "too-many", "word", "trailing-garbage", "empty-line", "bad-keyword"],
)
def test_host_harness_rejects_a_malformed_line(
    host_harness, tmp_path, text, line, message, steps_before
):
    path = tmp_path / "bad.txt"
    path.write_text(text)
    run = subprocess.run([host_harness["paper"], path], capture_output=True, text=True)
    assert run.returncode == 2
    assert f"line {line}:" in run.stderr and message in run.stderr, run.stderr
    assert len(run.stdout.splitlines()) == steps_before  # the steps before it were run


def test_host_harness_usage_errors(host_harness, tmp_path):
    for args in ([tmp_path / "missing.txt"], ["--bench"], ["--bench", "0"], ["a", "b"]):
        run = subprocess.run([host_harness["paper"], *args], capture_output=True, text=True)
        assert run.returncode == 2 and "harness" in run.stderr, (args, run.stderr)


def test_makefile_names_a_missing_policy_dir(tmp_path):
    run = _make("host", f"BUILD_DIR={tmp_path}")
    assert run.returncode != 0 and "POLICY_DIR is not set" in run.stderr
    run = _make("m4", f"POLICY_DIR={tmp_path}", f"BUILD_DIR={tmp_path}")
    assert run.returncode != 0 and "no cdrloa_policy_config.h" in run.stderr


# ---- (b) strict C99 for host and target --------------------------------------------------------


@pytest.mark.parametrize("target", ["host", pytest.param("cortex-m4f", marks=needs_cross)])
@pytest.mark.parametrize("mode", list(RUNS))
def test_runtime_and_network_compile_warning_free(mode, target, exported, tmp_path):
    c_dir = exported[mode] / "c"
    sources = sorted(c_dir.glob("*.c"))
    assert [p.name for p in sources if p.name.startswith("cdrloa_qnet_")], sources
    assert c_dir / "cdrloa_policy.c" in sources
    cc = ["cc"] if target == "host" else ["arm-none-eabi-gcc", *M4_ARCH]
    for source in sources:
        obj = tmp_path / f"{source.stem}.o"
        run = subprocess.run(
            [*cc, *WARN, "-O2", f"-I{c_dir}", "-c", source, "-o", obj],
            capture_output=True,
            text=True,
        )
        assert run.returncode == 0 and run.stderr == "", f"{source.name}:\n{run.stderr}"
        if target != "host":  # the flags took: an ARMv7E-M object passing floats in VFP registers
            attrs = subprocess.run(
                ["arm-none-eabi-readelf", "-A", obj], capture_output=True, text=True
            ).stdout
            assert "Tag_CPU_arch: v7E-M" in attrs and "Tag_ABI_VFP_args: VFP registers" in attrs


# ---- (c) Cortex-M4F under QEMU -----------------------------------------------------------------


def _qemu_recording(recordings, mode: str) -> Recording:
    if mode == "paper":
        return _merge(recordings["paper-calm"], recordings["paper-disturbed"])
    return recordings["relative-random"]


def _build_m4(exported, mode: str, rec: Recording, build: Path) -> Path:
    header = build / "episode.h"
    build.mkdir(parents=True, exist_ok=True)
    header.write_text(episode_header(rec))
    args = [f"POLICY_DIR={exported[mode] / 'c'}", f"EPISODE={header}", f"BUILD_DIR={build}"]
    _built(_make("m4", *args))
    elf = build / "m4" / "harness.elf"
    assert elf.is_file() and (build / "m4" / "harness.map").is_file()
    assert list((build / "m4" / "policy").glob("*.su"))  # -fstack-usage output
    return elf


@needs_cross
@pytest.mark.parametrize("mode", list(RUNS))
def test_m4_image_under_qemu_takes_the_recorded_actions(mode, exported, recordings, tmp_path):
    rec = _qemu_recording(recordings, mode)
    _build_m4(exported, mode, rec, tmp_path)
    args = [f"POLICY_DIR={exported[mode] / 'c'}", f"EPISODE={tmp_path / 'episode.h'}"]
    run = _make(
        "qemu",
        *args,
        f"BUILD_DIR={tmp_path}",
        f"QEMU_TIMEOUT={QEMU_TIMEOUT}",
        timeout=QEMU_TIMEOUT + 30,
    )
    assert run.returncode == 0, f"{run.stdout}\n{run.stderr}"
    assert f"0 of {rec.steps} actions differ from the recording: OK" in run.stdout
    assert f"{len(rec.actions)} episode(s), {rec.steps} steps" in run.stdout
    assert "qemu: exit code 0" in run.stdout
    assert re.search(r"stack high-water mark \d+ of 16384 bytes", run.stdout)


@needs_cross
def test_qemu_run_fails_on_a_recording_with_one_action_altered(exported, recordings, tmp_path):
    rec = _qemu_recording(recordings, "paper")
    episode, step = 1, 17
    actions = [a.copy() for a in rec.actions]
    actions[episode][step] = (actions[episode][step] + 1) % 4
    altered = dataclasses.replace(rec, actions=actions)
    elf = _build_m4(exported, "paper", altered, tmp_path)
    run = subprocess.run(
        [*QEMU, elf],
        capture_output=True,
        text=True,
        timeout=QEMU_TIMEOUT,
        stdin=subprocess.DEVNULL,
    )
    assert run.returncode == 1, f"{run.stdout}\n{run.stderr}"  # CDRLOA_M4_EXIT_MISMATCH
    assert f"mismatch: episode {episode} step {step}: " in run.stdout
    assert f"1 of {rec.steps} actions differ from the recording: FAIL" in run.stdout


@needs_cross
def test_qemu_run_fails_when_the_stack_overflows(exported, recordings, tmp_path):
    """A stack reservation smaller than what the run needs (its high-water mark with the default
    16 KiB, measured here first) is refused at build time, the message naming both numbers; an
    image built without the check must fail the run (exit 4), not pass it on whatever the
    overflow left in the heap below the stack."""
    rec = _qemu_recording(recordings, "paper")
    header = tmp_path / "episode.h"
    header.write_text(episode_header(rec))
    args = [f"POLICY_DIR={exported['paper'] / 'c'}", f"EPISODE={header}"]

    def run_elf(build: Path) -> subprocess.CompletedProcess:
        return subprocess.run(
            [*QEMU, build / "m4" / "harness.elf"],
            capture_output=True,
            text=True,
            timeout=QEMU_TIMEOUT,
            stdin=subprocess.DEVNULL,
        )

    _built(_make("m4", *args, f"BUILD_DIR={tmp_path / 'default'}"))
    enough = run_elf(tmp_path / "default")
    assert enough.returncode == 0, f"{enough.stdout}\n{enough.stderr}"
    mark = int(re.search(r"stack high-water mark (\d+) of", enough.stdout).group(1))
    small = mark * 2 // 3 // 8 * 8  # two thirds of the need
    build = [*args, f"BUILD_DIR={tmp_path / 'small'}", f"STACK_SIZE={small}"]
    refused = _make("m4", *build)
    assert refused.returncode != 0 and not (tmp_path / "small" / "m4" / "harness.elf").exists()
    assert re.search(
        rf"harness\.elf: worst call chain [\d,]+ B of stack \(cdrloa_policy_step alone: "
        rf"[\d,]+ B\) exceeds the {small:,} B reserved",
        refused.stderr,
    ), refused.stderr
    _built(_make("m4", *build, "STACK_CHECK=0"))
    run = run_elf(tmp_path / "small")
    assert run.returncode == 4, f"high-water mark {mark}: {run.stdout}\n{run.stderr}"
    assert "stack overflow" in run.stdout
