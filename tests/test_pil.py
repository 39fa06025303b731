"""Processor-in-the-loop: the exported C policy on the emulated Cortex-M4F (export/pil/pil.c,
``make -C export pil``), driven message by message from the host by cdrloa.export.pil, under
a real qemu-system-arm (no mocks).

(a) parity: closed-loop episodes recorded with the Python observation pipeline + onnxruntime
    (>= 50 per observation mode, interleaved over several lanes of one QEMU) get identical
    actions and bit-identical commands from the target, and the same as the host build of the
    runtime; a target built to flip one action fails that comparison at that step;
(b) cost: the instruction count's scale against a loop of known length, and its determinism;
(c) robustness: malformed messages get error replies and the session goes on; a lost framing,
    a fault and a stack overflow stop QEMU with their documented exit codes (2, 3, 4); the
    kit refuses at build time an image whose stack does not fit; QEMU dies with its host.
Skips unless arm-none-eabi-gcc, newlib and qemu-system-arm are installed (`make
embedded-toolchain` installs them; CI runs it).
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import cdrloa
from cdrloa.export import export
from cdrloa.export.pil import (
    HEADER,
    INSTRUCTIONS_RESOLUTION,
    MAGIC,
    PilBuildError,
    PilError,
    PilExited,
    PilFault,
    PilStackOverflow,
    PilTarget,
    PilTargetError,
    PilToolchainError,
    build_image,
    replay_episodes,
)
from cdrloa.export.recording import Recording, record_episodes, write_episodes_text
from cdrloa.policy.onnx_policy import OnnxPolicy
from cdrloa.training.config import load_config

REPO = Path(__file__).resolve().parents[1]
KIT = REPO / "export"
RUNS_DIR = REPO / "tests" / "data" / "runs"  # tests/data/make_fixtures.py
RUNS = {"paper": RUNS_DIR / "paper", "relative": RUNS_DIR / "relative"}
# mode -> [(env settings over the run's config, seeds)]: >= 50 episodes each. The paper-mode
# policy also flies random layouts (disturbed), so that its episodes differ from one another.
EPISODES = {
    "paper": [
        ({"scenario": "paper", "disturbance": False}, [0]),
        ({"scenario": "paper", "disturbance": 2.0}, [0]),
        ({"scenario": "random", "disturbance": True}, range(50)),
    ],
    "relative": [
        ({"scenario": "random"}, range(10000, 10050)),
        ({"scenario": "random", "disturbance": True}, range(10050, 10055)),
    ],
}
LANES = 8  # episodes interleaved per QEMU in the parity test


def _missing_cross_tools() -> str | None:
    for tool in ("arm-none-eabi-gcc", "arm-none-eabi-objdump", "qemu-system-arm", "make"):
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
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> dict[str, Path]:
    """policy mode -> export directory (policy.onnx, c/) of the committed run."""
    base = tmp_path_factory.mktemp("export")
    return {mode: export(run, base / mode, fmu_versions=()).out_dir for mode, run in RUNS.items()}


@pytest.fixture(scope="module")
def recordings(exported) -> dict[str, Recording]:
    """Closed-loop episodes: the Python pipeline + onnxruntime on the exported policy.onnx."""
    out = {}
    for mode, parts in EPISODES.items():
        policy = OnnxPolicy(exported[mode] / "policy.onnx")
        merged = None
        for overrides, seeds in parts:
            settings = {**load_config(RUNS[mode] / "config.toml").env, **overrides}
            env = gym.make(cdrloa.ENV_ID, **settings)
            try:
                rec = record_episodes(env, policy, seeds)
            finally:
                env.close()
            if merged is None:
                merged = rec
            else:
                for name in ("sensors", "observations", "actions", "taus"):
                    getattr(merged, name).extend(getattr(rec, name))
        out[mode] = merged
    return out


@pytest.fixture(scope="module")
def images(exported, tmp_path_factory) -> dict[str, Path]:
    """policy mode -> pil.elf (make -C export pil)."""
    return {
        mode: build_image(out / "c", tmp_path_factory.mktemp(f"pil-{mode}"))
        for mode, out in exported.items()
    }


@pytest.fixture(scope="module")
def host_runtime(exported, recordings, tmp_path_factory) -> dict[str, tuple]:
    """policy mode -> (actions, taus) per step from the host build of the same C (make host)."""
    out = {}
    for mode, export_dir in exported.items():
        build = tmp_path_factory.mktemp(f"host-{mode}")
        make = ["make", "--no-print-directory", "-C", str(KIT), "host"]
        run = subprocess.run(
            [*make, f"POLICY_DIR={export_dir / 'c'}", f"BUILD_DIR={build}"],
            capture_output=True,
            text=True,
        )
        assert run.returncode == 0, run.stderr
        text = write_episodes_text(recordings[mode], build / "episodes.txt")
        run = subprocess.run([build / "host" / "harness", text], capture_output=True, text=True)
        assert run.returncode == 0, run.stderr
        rows = [line.split() for line in run.stdout.splitlines()]
        out[mode] = (
            np.array([int(r[0]) for r in rows]),
            np.array([[float(r[1]), float(r[2])] for r in rows]),
        )
    return out


def _differences(replays, rec: Recording) -> list[tuple[int, int, int, int]]:
    """(episode, step, target's action, recorded action) wherever they differ (over the
    recording's first len(replays) episodes)."""
    out = []
    for e, (got, expected) in enumerate(zip(replays, rec.actions[: len(replays)], strict=True)):
        for t in np.flatnonzero(got.actions != expected):
            out.append((e, int(t), int(got.actions[t]), int(expected[t])))
    return out


def _bits(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float64).view(np.uint64)


# ---- (a) parity ----------------------------------------------------------------------------------


@needs_cross
@pytest.mark.parametrize("mode", list(RUNS))
def test_the_target_takes_the_pipelines_actions_and_the_host_runtimes_commands(
    mode, recordings, images, host_runtime
):
    rec = recordings[mode]
    assert len(rec.actions) >= 50
    assert len(np.unique(np.concatenate(rec.actions))) == 4  # every action occurs
    with PilTarget(images[mode]) as target:
        assert target.info.sensors == len(rec.sensor_names) and target.info.lanes >= LANES
        replays = replay_episodes(target, rec.sensors, lanes=LANES)
    assert target.exit_code == 0
    assert _differences(replays, rec) == []
    got_taus = np.concatenate([r.taus for r in replays])
    np.testing.assert_array_equal(_bits(got_taus), _bits(np.concatenate(rec.taus)))
    host_actions, host_taus = host_runtime[mode]
    np.testing.assert_array_equal(np.concatenate([r.actions for r in replays]), host_actions)
    np.testing.assert_array_equal(_bits(got_taus), _bits(host_taus))
    instructions = np.concatenate([r.instructions for r in replays])
    assert np.all(instructions % INSTRUCTIONS_RESOLUTION == 0)
    assert 10_000 < instructions.min() <= instructions.max() < 2_000_000
    print(
        f"{mode}: {len(rec.actions)} episodes, {rec.steps} steps; instructions per "
        f"cdrloa_policy_step min {instructions.min()}, median {np.median(instructions):.0f}, "
        f"max {instructions.max()}"
    )


@needs_cross
def test_a_target_that_flips_one_action_fails_the_comparison(exported, recordings, tmp_path):
    rec = recordings["paper"]
    episode, step = 3, 17
    nth = sum(len(a) for a in rec.actions[:episode]) + step + 1  # one lane: steps in order
    image = build_image(
        exported["paper"] / "c", tmp_path, cflags=f"-DCDRLOA_PIL_TEST_FLIP_STEP={nth}"
    )
    with pytest.raises(PilError, match="built with a test hook"):
        PilTarget(image)
    with PilTarget(image, allow_test_hooks=True) as target:
        assert target.info.test_hooks
        replays = replay_episodes(target, rec.sensors[:6], lanes=1)
    expected = int(rec.actions[episode][step])
    assert _differences(replays, rec) == [(episode, step, (expected + 1) % 4, expected)]


@needs_cross
@pytest.mark.parametrize("mode", list(RUNS))
def test_the_host_and_target_agree_bit_for_bit_on_recorded_sensors_over_lanes_in_any_order(
    mode, recordings, images
):
    """Lanes are independent: the same episodes on 1 lane and on 5 lanes give the same
    replies, and the instruction count of a step does not depend on the interleaving."""
    episodes = recordings[mode].sensors[:10]
    with PilTarget(images[mode]) as target:
        one = replay_episodes(target, episodes, lanes=1)
        five = replay_episodes(target, episodes, lanes=5)
    for a, b in zip(one, five, strict=True):
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(_bits(a.taus), _bits(b.taus))
        assert np.all(np.abs(a.instructions - b.instructions) <= INSTRUCTIONS_RESOLUTION)


# ---- (b) the instruction count ---------------------------------------------------------------


@needs_cross
def test_the_instruction_count_has_the_scale_of_a_loop_of_known_length(images, recordings):
    """-icount shift=0: 1 ns of virtual time per instruction; SysTick at 25 MHz: 40
    instructions per tick. A loop of exactly 2n instructions must measure 2n, give or take
    one tick, at every length; and two fresh QEMUs count the same steps alike."""
    with PilTarget(images["paper"]) as target:
        for n in (1_000, 10_000, 100_000, 1_000_000, 4_000_000):
            measured = target.calibrate(n)
            assert abs(measured - 2 * n) <= INSTRUCTIONS_RESOLUTION, (n, measured)
        with pytest.raises(PilTargetError, match="iterations must be >= 1"):
            target.calibrate(0)
    counts = []
    for _ in range(2):
        with PilTarget(images["paper"]) as target:
            replays = replay_episodes(target, recordings["paper"].sensors[:3], lanes=2)
        counts.append(np.concatenate([r.instructions for r in replays]))
    np.testing.assert_array_equal(counts[0], counts[1])  # deterministic


# ---- (c) robustness ------------------------------------------------------------------------------


def _header(kind: str, count: int, length: int) -> bytes:
    return HEADER.pack(MAGIC, ord(kind), count, length)


@needs_cross
def test_malformed_messages_get_error_replies_and_the_session_goes_on(images, recordings):
    sensors = recordings["relative"].sensors[0]
    record = struct.pack("<HHI", 0, 1, 0) + sensors[0].astype("<f8").tobytes()
    bad = {
        "unknown type": (_header("Z", 0, 3) + b"abc", 2, "unknown message type 90"),
        "no records": (_header("S", 0, 0), 3, "count 0 must be in 1..64"),
        "too many records": (
            _header("S", 65, 65 * len(record)) + record * 65,
            3,
            "count 65 must be in 1..64",
        ),
        "wrong length": (
            _header("S", 1, 100) + bytes(100),
            4,
            f"payload length 100, expected {len(record)}",
        ),
        "lane out of range": (
            _header("S", 1, len(record)) + b"\x40\x00" + record[2:],
            5,
            "lane 64 is out of range",
        ),
        "unknown flag": (
            _header("S", 1, len(record)) + struct.pack("<HHI", 0, 2, 0) + record[8:],
            6,
            "flags 2 has unknown bits",
        ),
        "reset lane out of range": (
            _header("R", 2, 4) + struct.pack("<HH", 0, 99),
            5,
            "reset record 1: lane 99 is out of range",
        ),
        "hello with a count": (_header("H", 1, 0), 3, "count 1 must be 0"),
    }
    with PilTarget(images["relative"]) as target:
        reference = target.step(0, sensors[0], reset=True)
        for name, (data, code, text) in bad.items():
            kind, got_code, payload = target.send_raw(data)
            assert (chr(kind), got_code) == ("e", code), name
            assert text in payload.decode(), (name, payload)
            assert target.step(0, sensors[0], reset=True)[:3] == reference[:3], name  # in sync
        with pytest.raises(ValueError, match="lanes must be in 0..63"):  # the host checks too
            target.step(64, sensors[0])
        with pytest.raises(ValueError, match=r"sensors must be \(1, 21\)"):
            target.step(0, sensors[0][:-1])


@needs_cross
def test_a_lost_framing_and_a_cut_message_stop_the_target_with_exit_code_2(images, recordings):
    with PilTarget(images["paper"]) as target:
        kind, code, payload = target.send_raw(b"\x00" * 8)
        assert (chr(kind), code) == ("e", 1) and b"bad magic byte 0" in payload
        with pytest.raises(PilExited, match="exit code 2") as stopped:
            target.step(0, recordings["paper"].sensors[0][0])
        assert stopped.value.exit_code == 2 and "framing lost" in stopped.value.console
    with PilTarget(images["paper"]) as target:
        target._proc.stdin.write(_header("S", 1, 64)[:5])
        target._proc.stdin.close()
        assert target._proc.wait(timeout=30) == 2
        assert "end of input inside a message header" in target.console


@needs_cross
def test_a_non_finite_sensor_gives_action_minus_one_and_changes_nothing(images, recordings):
    sensors = recordings["paper"].sensors[1]
    with PilTarget(images["paper"]) as target:
        clean = [target.step(0, s, reset=(t == 0)) for t, s in enumerate(sensors[:4])]
        for bad in (np.nan, np.inf, -np.inf):
            target.step(1, sensors[0], reset=True)
            target.step(1, sensors[1])
            broken = sensors[2].copy()
            broken[3] = bad
            held = target.step(1, broken)
            assert held.action == -1 and (held.tau_u, held.tau_r) == clean[1][1:3]
            assert target.step(1, sensors[2])[:3] == clean[2][:3]  # as if it never came
            assert target.step(1, sensors[3])[:3] == clean[3][:3]


@needs_cross
def test_a_fault_on_the_target_exits_3_and_names_the_fault(exported, recordings, tmp_path):
    image = build_image(exported["paper"] / "c", tmp_path, cflags="-DCDRLOA_PIL_TEST_FAULT_STEP=3")
    target = PilTarget(image, allow_test_hooks=True)
    sensors = recordings["paper"].sensors[0]
    target.step(0, sensors[0], reset=True)
    target.step(0, sensors[1])
    with pytest.raises(PilFault, match=r"HardFault \(CFSR 0x00010000 UNDEFINSTR") as fault:
        target.step(0, sensors[2])
    assert fault.value.exit_code == 3 and "exit code 3" in str(fault.value)
    assert target.close() == 3


SMALL_STACK = 2048  # below what the small fixture network's call chain needs


@needs_cross
def test_the_kit_refuses_an_image_whose_stack_does_not_fit(exported, recordings, tmp_path):
    with pytest.raises(PilBuildError) as refused:
        build_image(exported["relative"] / "c", tmp_path / "small", stack_size=SMALL_STACK)
    message = str(refused.value)
    worst = re.search(
        rf"worst call chain ([\d,]+) B of stack \(cdrloa_policy_step alone: "
        rf"([\d,]+) B\) exceeds the {SMALL_STACK:,} B reserved",
        message,
    )
    assert worst, message
    chain, policy = (int(g.replace(",", "")) for g in worst.groups())
    assert policy <= chain and SMALL_STACK < chain < 16384
    assert f"STACK_SIZE={chain}" in message
    assert not (tmp_path / "small" / "pil" / "pil.elf").exists()  # no image left behind
    # the same image built all the same (STACK_CHECK=0) overflows at run time: exit 4
    subprocess.run(
        [
            "make",
            "--no-print-directory",
            "-C",
            str(KIT),
            "pil",
            f"POLICY_DIR={exported['relative'] / 'c'}",
            f"BUILD_DIR={tmp_path / 'small'}",
            f"STACK_SIZE={SMALL_STACK}",
            "STACK_CHECK=0",
        ],
        check=True,
        capture_output=True,
    )
    with PilTarget(tmp_path / "small" / "pil" / "pil.elf") as target:
        assert target.info.stack_reserved == SMALL_STACK
        with pytest.raises(PilStackOverflow, match="exit code 4") as overflow:
            target.step(0, recordings["relative"].sensors[0][0], reset=True)
        assert overflow.value.exit_code == 4 and "stack overflow" in overflow.value.console
    # a reservation that fits the chain exactly is accepted
    build_image(exported["relative"] / "c", tmp_path / "exact", stack_size=chain)


@needs_cross
def test_qemu_dies_with_its_host(images):
    """The host killed with SIGKILL (no close, no finalizer): QEMU must not stay behind."""
    script = (
        "import sys, time\n"
        "from cdrloa.export.pil import PilTarget\n"
        f"t = PilTarget({str(images['paper'])!r})\n"
        "print(t.pid, flush=True)\n"
        "time.sleep(600)\n"
    )
    host = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        qemu_pid = int(host.stdout.readline())
        assert _alive(qemu_pid)
        os.kill(host.pid, signal.SIGKILL)
        host.wait(timeout=10)
        deadline = time.monotonic() + 10
        while _alive(qemu_pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(qemu_pid), "QEMU outlived its host"
    finally:
        host.kill()


@needs_cross
def test_a_hung_target_times_out_and_dies_with_its_host(exported, recordings, tmp_path):
    """A target that never answers: the driver gives up after its timeout and kills QEMU; and
    a host killed meanwhile takes QEMU along (PR_SET_PDEATHSIG: stdin's end of input cannot
    stop a firmware that no longer reads it)."""
    image = build_image(exported["paper"] / "c", tmp_path, cflags="-DCDRLOA_PIL_TEST_HANG_STEP=2")
    sensors = recordings["paper"].sensors[0]
    target = PilTarget(image, allow_test_hooks=True, timeout=2.0)
    target.step(0, sensors[0], reset=True)
    with pytest.raises(PilError, match="no reply within 2 s"):
        target.step(0, sensors[1])
    assert target.exit_code is not None  # killed
    script = (
        "import numpy as np\n"
        "from cdrloa.export.pil import PilTarget\n"
        f"t = PilTarget({str(image)!r}, allow_test_hooks=True, timeout=600)\n"
        "s = np.zeros(t.info.sensors)\n"
        "t.step(0, s)\n"
        "print(t.pid, flush=True)\n"
        "t.step(0, s)\n"  # the target loops forever: this waits
    )
    host = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    qemu_pid = None
    try:
        qemu_pid = int(host.stdout.readline())
        time.sleep(0.5)  # the target is in its endless loop now
        assert _alive(qemu_pid)
        os.kill(host.pid, signal.SIGKILL)
        host.wait(timeout=10)
        deadline = time.monotonic() + 10
        while _alive(qemu_pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(qemu_pid), "a hung QEMU outlived its host"
    finally:
        host.kill()
        if qemu_pid is not None and _alive(qemu_pid):
            os.kill(qemu_pid, signal.SIGKILL)


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, IndexError):
        return False
    return state != "Z"


def test_missing_qemu_names_the_make_target(tmp_path):
    image = tmp_path / "pil.elf"
    image.write_bytes(b"\x7fELF")
    with pytest.raises(PilToolchainError, match="make embedded-toolchain"):
        PilTarget(image, qemu="qemu-system-arm-that-does-not-exist")
    with pytest.raises(PilError, match="no such PIL image"):
        PilTarget(tmp_path / "missing.elf")


# ---- the footprint function ----------------------------------------------------------------


@needs_cross
def test_kit_footprint_reports_flash_ram_stack_and_instructions(exported, images, recordings):
    import onnx

    from cdrloa.export.footprint import kit_footprint

    for mode, state_bytes in (("paper", 184), ("relative", 424)):
        static = kit_footprint(images[mode])
        assert static.instructions is None and static.state_bytes is None
        graph = onnx.load(exported[mode] / "policy.onnx").graph
        weights = sum(int(np.prod(t.dims)) for t in graph.initializer)  # float32 each
        assert static.policy_flash == static.network_flash + static.runtime_flash
        assert 4 * weights <= static.network_flash < 4 * weights + 8192
        assert static.policy_ram == 0  # the state is the caller's
        assert static.image_flash > static.policy_flash + static.library_flash
        assert static.stack_reserved == 16384
        assert 1000 < static.policy_stack < static.program_stack < static.stack_reserved
        run = kit_footprint(images[mode], sensors=recordings[mode].sensors[:4], lanes=4)
        assert run.state_bytes == state_bytes
        stats = run.instructions
        assert stats.steps == sum(len(s) for s in recordings[mode].sensors[:4])
        assert 10_000 < stats.min <= stats.median <= stats.max < 2_000_000
        assert stats.estimate_ms(168e6) == pytest.approx(stats.median / 168e3)
        assert run.as_dict()["instructions"]["median"] == stats.median


SHIPPED = REPO / "policies" / "avoid"
KIT_FLASH, KIT_STACK = 128 * 1024, 12 * 1024  # the budget the shipped policy must fit


@needs_cross
def test_the_shipped_policy_fits_the_kit_as_it_ships_and_flies_as_onnxruntime_on_the_target(
    tmp_path,
):
    """policies/avoid exported: network + runtime within the flash budget, its worst call chain
    within the stack budget and the image's default stack, and on the target the actions of the
    Python pipeline + onnxruntime over closed-loop episodes (calm, delayed and disturbed)."""
    result = export(SHIPPED, tmp_path / "export", fmu_versions=())
    kit = result.kit
    assert kit["measured"], kit.get("reason")
    assert kit["policy_flash"] <= KIT_FLASH and kit["policy_stack"] <= KIT_STACK
    assert kit["stack_reserved"] == 16384 and kit["program_stack"] <= kit["stack_reserved"]
    settings = load_config(SHIPPED / "config.toml").env
    env = gym.make(cdrloa.ENV_ID, **{**settings, "actuation_delay": [0.0, 0.6]})
    try:
        rec = record_episodes(env, OnnxPolicy(result.onnx_path), range(2026, 2034))
    finally:
        env.close()
    with PilTarget(build_image(result.out_dir / "c", tmp_path / "pil")) as target:
        replays = replay_episodes(target, rec.sensors, lanes=LANES)
    assert target.exit_code == 0
    assert rec.steps >= 150 and _differences(replays, rec) == []
