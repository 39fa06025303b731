"""Processor-in-the-loop: the exported C policy on the emulated Cortex-M4F, driven from the host.

The firmware is ``export/pil/pil.c`` built by the embedded kit (``make -C export pil
POLICY_DIR=OUT/c`` -> ``build/pil/pil.elf``) for QEMU's ``mps2-an386`` board. :class:`PilTarget`
starts ``qemu-system-arm`` once, with ``-icount shift=0`` (the virtual clock advances 1 ns per
guest instruction, deterministically), and exchanges one binary message per round trip with
it over QEMU's stdin/stdout (semihosting on the target side): raw sensor values in, the
action, tau_u, tau_r and the instruction count of that ``cdrloa_policy_step`` call out. Each
lane is an independent ``cdrloa_policy_state`` on the target, reset per episode (never QEMU),
so a batch of episodes is interleaved over the lanes and a round trip carries one step of
every lane. The protocol (framing, byte order, message types, errors) is documented in
``export/README.md``, "Processor-in-the-loop"; ``instructions`` counts guest instructions at a
resolution of 40 (one SysTick tick of the board's 25 MHz clock), not cycles.

QEMU never outlives its host: it exits when its stdin closes (the firmware reads end of input
and stops), and on Linux, started from the main thread, it also gets ``PR_SET_PDEATHSIG`` =
SIGKILL (``setpriv``), so even a target stuck in a loop dies with the Python process. Errors
name the problem: QEMU missing, a target that reports a bad message, a fault (its name and
exit code 3), a stack overflow (exit code 4).

Standard library and numpy only: no torch, no gymnasium, no onnxruntime.
"""

from __future__ import annotations

import os
import re
import select
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
import weakref
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

KIT_DIR = Path(__file__).resolve().parents[2] / "export"  # the embedded kit, in a checkout
QEMU = "qemu-system-arm"
QEMU_MACHINE = ("-M", "mps2-an386", "-nodefaults", "-display", "none")
QEMU_ICOUNT = ("-icount", "shift=0")  # 1 ns of virtual time per instruction
QEMU_SEMIHOSTING = ("-semihosting-config", "enable=on,target=native")
PROTOCOL_VERSION = 1
MAGIC = 0xC7
HEADER = struct.Struct("<BBHI")  # magic, type, count, payload length
INFO = struct.Struct("<HHHHHHIIII4x64s32s")  # the 'h' payload (128 bytes)
REPLY = np.dtype([("action", "<i4"), ("instructions", "<u4"), ("tau_u", "<f8"), ("tau_r", "<f8")])
INSTRUCTIONS_RESOLUTION = 40  # instructions per SysTick tick (25 MHz at 1 ns per instruction)
# QEMU's exit status = the firmware's (export/m4/cdrloa_m4.h)
EXIT_CODES = {
    0: "ok",
    1: "actions differ from the recording (harness image)",
    2: "bad input: framing lost or a message cut short",
    3: "a fault",
    4: "stack overflow",
}
# error codes of an 'e' reply
ERRORS = {
    1: "bad magic",
    2: "unknown type",
    3: "bad count",
    4: "bad length",
    5: "bad lane",
    6: "bad field",
}
TOOLCHAIN_HINT = (
    "install the embedded toolchain with `make embedded-toolchain` (Debian/Ubuntu, as root)"
)


class PilError(RuntimeError):
    """The PIL target cannot be built, started or driven."""


class PilToolchainError(PilError):
    """qemu-system-arm, make or the cross compiler is missing."""


class PilBuildError(PilError):
    """``make -C export pil`` failed (the message carries its output, e.g. the stack check)."""


class PilTargetError(PilError):
    """The target answered a message with an error reply; the session goes on."""

    def __init__(self, code: int, message: str):
        super().__init__(
            f"the PIL target refused the message: {message} (error {code}, "
            f"{ERRORS.get(code, 'unknown')})"
        )
        self.code, self.target_message = code, message


class PilExited(PilError):
    """QEMU stopped while a reply was awaited (``exit_code``: the firmware's, see EXIT_CODES)."""

    def __init__(self, message: str, exit_code: int | None, console: str):
        super().__init__(message)
        self.exit_code, self.console = exit_code, console


class PilFault(PilExited):
    """The target took a fault (HardFault, ...): exit code 3."""


class PilStackOverflow(PilExited):
    """The target's stack reservation was used up: exit code 4."""


class StepResult(NamedTuple):
    action: int  # -1: a sensor value was not finite (the commands in force are returned)
    tau_u: float
    tau_r: float
    instructions: int  # guest instructions of the cdrloa_policy_step call (resolution 40)


@dataclass(frozen=True)
class BatchResult:
    actions: np.ndarray  # (n,) int64
    taus: np.ndarray  # (n, 2) float64: tau_u, tau_r in force after the step
    instructions: np.ndarray  # (n,) int64


@dataclass(frozen=True)
class TargetInfo:
    """What the image says about itself in its hello reply."""

    version: int
    sensors: int
    actions: int
    lanes: int
    frames: int
    features: int
    state_bytes: int  # sizeof(cdrloa_policy_state) on the target
    timer_hz: int
    stack_reserved: int  # bytes
    test_hooks: bool  # built with a CDRLOA_PIL_TEST_* hook: not for validation
    onnx_sha256: str
    network: str


def qemu_command(image: str | Path, qemu: str = QEMU) -> list[str]:
    return [qemu, *QEMU_MACHINE, *QEMU_ICOUNT, *QEMU_SEMIHOSTING, "-kernel", str(image)]


def build_image(
    policy_dir: str | Path,
    build_dir: str | Path | None = None,
    *,
    lanes: int = 64,
    stack_size: int | None = None,
    cflags: str = "",
    kit_dir: str | Path = KIT_DIR,
    make: str = "make",
    timeout: float = 600.0,
) -> Path:
    """``make -C kit pil POLICY_DIR=policy_dir`` -> the path of ``pil.elf`` (under
    ``build_dir/pil``, default the kit's ``build/``). ``cflags``: extra flags for pil.c (the
    test hooks). Raises PilBuildError with make's output (e.g. the stack check's refusal)."""
    kit = Path(kit_dir)
    if not (kit / "Makefile").is_file() or not (kit / "pil" / "pil.c").is_file():
        raise PilError(
            f"the embedded kit is not at {kit} (export/ of a cdrloa checkout): pass "
            "kit_dir, or build pil.elf with `make -C export pil` and pass the image"
        )
    for tool in (make, "arm-none-eabi-gcc"):
        if shutil.which(tool) is None:
            raise PilToolchainError(f"{tool} not found: {TOOLCHAIN_HINT}")
    build = Path(build_dir) if build_dir is not None else kit / "build"
    args = [
        make,
        "--no-print-directory",
        "-C",
        str(kit),
        "pil",
        f"POLICY_DIR={Path(policy_dir).resolve()}",
        f"BUILD_DIR={build.resolve()}",
        f"PIL_LANES={int(lanes)}",
        f"PIL_CFLAGS={cflags}",
        f"PYTHON={sys.executable}",
    ]
    if stack_size is not None:
        args.append(f"STACK_SIZE={int(stack_size)}")
    result = subprocess.run(
        args, capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL
    )
    if result.returncode != 0:
        output = (result.stderr.strip() or result.stdout.strip())[-3000:]
        raise PilBuildError(
            f"building the PIL image failed (make exit {result.returncode}):\n{output}"
        )
    return build.resolve() / "pil" / "pil.elf"


def _dies_with_host(command: list[str]) -> tuple[list[str], object]:
    """(command, preexec_fn) that make QEMU receive SIGKILL when this thread ends (Linux's
    PR_SET_PDEATHSIG): through util-linux's ``setpriv --pdeathsig KILL`` when present, else a
    prctl call between fork and exec. The "parent" of PR_SET_PDEATHSIG is the thread that
    started the child, so it is set only from the main thread; elsewhere (and off Linux) the
    end of QEMU's stdin still stops the firmware, unless the target hangs."""
    if not sys.platform.startswith("linux") or threading.current_thread() is not (
        threading.main_thread()
    ):
        return command, None
    setpriv = shutil.which("setpriv")
    if setpriv:
        return [setpriv, "--pdeathsig", "KILL", "--", *command], None
    import ctypes

    prctl = ctypes.CDLL(None, use_errno=True).prctl  # resolved here, not in the child

    def die_with_parent() -> None:
        prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG

    return command, die_with_parent


class PilTarget:
    """One QEMU running the PIL firmware; use as a context manager or call :meth:`close`.

    ``image``: a ``pil.elf`` (see :func:`build_image` / :meth:`from_policy_dir`). ``timeout``:
    seconds to wait for any one reply. ``onnx_sha256``: refuse an image built from another
    policy. ``allow_test_hooks``: accept an image built with a test hook (tests only)."""

    def __init__(
        self,
        image: str | Path,
        *,
        qemu: str = QEMU,
        timeout: float = 60.0,
        onnx_sha256: str | None = None,
        allow_test_hooks: bool = False,
    ):
        self.image = Path(image)
        if not self.image.is_file():
            raise PilError(
                f"{self.image}: no such PIL image (build it with `make -C export pil "
                "POLICY_DIR=OUT/c`)"
            )
        if shutil.which(qemu) is None:
            raise PilToolchainError(f"{qemu} not found: {TOOLCHAIN_HINT}")
        self.timeout = timeout
        self._console = tempfile.TemporaryFile()  # QEMU's stderr: the target's console
        command, preexec = _dies_with_host(qemu_command(self.image, qemu))
        self._proc = subprocess.Popen(
            command,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._console,
            bufsize=0,
            preexec_fn=preexec,
        )
        self._finalizer = weakref.finalize(self, _shutdown, self._proc, self._console)
        self._closed = False
        try:
            self.info = self._hello()
            if onnx_sha256 is not None and self.info.onnx_sha256 != onnx_sha256:
                raise PilError(
                    f"{self.image} holds the policy {self.info.onnx_sha256[:12]}..., "
                    f"not {onnx_sha256[:12]}...: rebuild it from this export"
                )
            if self.info.test_hooks and not allow_test_hooks:
                raise PilError(
                    f"{self.image} was built with a test hook (CDRLOA_PIL_TEST_*): "
                    "its answers are falsified on purpose; rebuild without PIL_CFLAGS"
                )
        except BaseException:
            self.close()
            raise
        self._records = np.dtype(
            [
                ("lane", "<u2"),
                ("flags", "<u2"),
                ("reserved", "<u4"),
                ("sensors", "<f8", (self.info.sensors,)),
            ]
        )

    @classmethod
    def from_policy_dir(
        cls,
        policy_dir: str | Path,
        build_dir: str | Path | None = None,
        *,
        lanes: int = 64,
        stack_size: int | None = None,
        cflags: str = "",
        **kwargs,
    ) -> PilTarget:
        """Builds the image from an export's ``c/`` directory and starts it; the image must
        hold that directory's policy (its CDRLOA_POLICY_ONNX_SHA256)."""
        image = build_image(
            policy_dir, build_dir, lanes=lanes, stack_size=stack_size, cflags=cflags
        )
        config = (Path(policy_dir) / "cdrloa_policy_config.h").read_text()
        found = re.search(r'#define CDRLOA_POLICY_ONNX_SHA256 "([0-9a-f]{64})"', config)
        kwargs.setdefault("onnx_sha256", found.group(1) if found else None)
        return cls(image, **kwargs)

    # ---- messages ----------------------------------------------------------------------------

    def reset(self, lane: int) -> None:
        """Starts an episode on ``lane``: empty history, tau_u = tau_r = 0."""
        self.reset_many([lane])

    def reset_many(self, lanes: Sequence[int]) -> None:
        lanes = np.asarray(lanes, dtype="<u2").reshape(-1)
        for first in range(0, len(lanes), self.info.lanes):
            chunk = lanes[first : first + self.info.lanes]
            self._exchange(ord("R"), len(chunk), chunk.tobytes(), ord("r"))

    def step(self, lane: int, sensors, *, reset: bool = False) -> StepResult:
        """One ``cdrloa_policy_step`` on ``lane`` (after a reset of it when ``reset``)."""
        out = self.step_many(
            [lane], np.asarray(sensors, dtype=float).reshape(1, -1), resets=[reset]
        )
        return StepResult(
            int(out.actions[0]),
            float(out.taus[0, 0]),
            float(out.taus[0, 1]),
            int(out.instructions[0]),
        )

    def step_many(self, lanes: Sequence[int], sensors, resets=None) -> BatchResult:
        """One step of each listed lane, in order, as few round trips as the image's lane
        count allows: ``sensors`` (n, sensors) float64 (bit patterns are sent as they are),
        ``resets``: optional (n,) bools, reset that lane before its step."""
        lanes = np.asarray(lanes, dtype=np.int64).reshape(-1)
        sensors = np.asarray(sensors, dtype=np.float64)
        n = len(lanes)
        if sensors.shape != (n, self.info.sensors):
            raise ValueError(f"sensors must be ({n}, {self.info.sensors}), got {sensors.shape}")
        if n and (lanes.min() < 0 or lanes.max() >= self.info.lanes):
            raise ValueError(f"lanes must be in 0..{self.info.lanes - 1}, got {lanes.tolist()}")
        records = np.zeros(n, self._records)
        records["lane"] = lanes
        records["sensors"] = sensors
        if resets is not None:
            records["flags"] = np.asarray(resets, dtype=bool).reshape(n)
        replies = []
        for first in range(0, n, self.info.lanes):
            chunk = records[first : first + self.info.lanes]
            count, payload = self._exchange(ord("S"), len(chunk), chunk.tobytes(), ord("s"))
            if count != len(chunk) or len(payload) != count * REPLY.itemsize:
                self._garbled(
                    f"a step reply of {count} records / {len(payload)} bytes for "
                    f"{len(chunk)} records"
                )
            replies.append(np.frombuffer(payload, REPLY))
        reply = np.concatenate(replies) if replies else np.zeros(0, REPLY)
        return BatchResult(
            reply["action"].astype(np.int64),
            np.stack([reply["tau_u"], reply["tau_r"]], axis=1).astype(np.float64),
            reply["instructions"].astype(np.int64),
        )

    def calibrate(self, iterations: int) -> int:
        """Instructions the target measures for a loop of exactly 2 x ``iterations``
        instructions, timed like a step (the scale check of the instruction count)."""
        _, payload = self._exchange(ord("C"), 0, struct.pack("<I", iterations), ord("c"))
        got, measured = struct.unpack("<II", payload)
        if got != iterations:
            self._garbled(f"a calibration reply for {got} iterations, not {iterations}")
        return measured

    def send_raw(self, data: bytes) -> tuple[int, int, bytes]:
        """Writes ``data`` as it is and reads one reply: (type, count, payload). For tests of
        the target's input checks; an error reply is returned, not raised."""
        self._write(data)
        return self._read_message()

    # ---- the channel ---------------------------------------------------------------------------

    def _hello(self) -> TargetInfo:
        _, payload = self._exchange(ord("H"), 0, b"", ord("h"))
        if len(payload) != INFO.size:
            self._garbled(f"a hello reply of {len(payload)} bytes, not {INFO.size}")
        f = INFO.unpack(payload)
        info = TargetInfo(
            version=f[0],
            sensors=f[1],
            actions=f[2],
            lanes=f[3],
            frames=f[4],
            features=f[5],
            state_bytes=f[6],
            timer_hz=f[7],
            stack_reserved=f[8],
            test_hooks=bool(f[9] & 1),
            onnx_sha256=f[10].decode("ascii"),
            network=f[11].rstrip(b"\0").decode("ascii"),
        )
        if info.version != PROTOCOL_VERSION:
            raise PilError(
                f"{self.image} speaks PIL protocol {info.version}, this host "
                f"{PROTOCOL_VERSION}: rebuild the image from this checkout's kit"
            )
        return info

    def _exchange(self, kind: int, count: int, payload: bytes, expect: int) -> tuple[int, bytes]:
        self._write(HEADER.pack(MAGIC, kind, count, len(payload)) + payload)
        kind_got, count_got, reply = self._read_message()
        if kind_got == ord("e"):
            raise PilTargetError(count_got, reply.decode("ascii", "replace"))
        if kind_got != expect:
            self._garbled(f"reply type {chr(kind_got)!r} to a {chr(kind)!r} message")
        return count_got, reply

    def _write(self, data: bytes) -> None:
        if self._closed:
            raise PilError("the PIL target is closed")
        view = memoryview(data)
        try:
            while view:  # a raw pipe may take less than all of it
                view = view[self._proc.stdin.write(view) :]
        except OSError:  # BrokenPipeError: QEMU is gone
            self._stopped("while a message was sent")

    def _read_message(self) -> tuple[int, int, bytes]:
        magic, kind, count, length = HEADER.unpack(self._read_exactly(HEADER.size))
        if magic != MAGIC:
            self._garbled(f"magic byte {magic:#04x}")
        return kind, count, self._read_exactly(length)

    def _read_exactly(self, n: int) -> bytes:
        chunks, got, fd = [], 0, self._proc.stdout.fileno()
        deadline = time.monotonic() + self.timeout
        while got < n:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                self._kill()
                raise PilError(
                    f"the PIL target sent no reply within {self.timeout:g} s (QEMU "
                    f"killed){self._console_suffix()}"
                )
            chunk = os.read(fd, n - got)
            if not chunk:
                self._stopped("while a reply was awaited")
            chunks.append(chunk)
            got += len(chunk)
        return b"".join(chunks)

    def _console_text(self) -> str:
        self._console.seek(0)
        text = self._console.read().decode("utf-8", "replace")
        # QEMU's own warning about the board's unconnected Ethernet is not the target's
        return "\n".join(line for line in text.splitlines() if "has no peer" not in line)

    def _console_suffix(self) -> str:
        text = self._console_text().strip()
        return f"; console: {text[-1500:]}" if text else ""

    def _stopped(self, when: str) -> None:
        try:
            code = self._proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self._kill()
            code = None
        self._closed = True
        console = self._console_text().strip()
        meaning = EXIT_CODES.get(code, "not a firmware exit code (QEMU itself failed?)")
        message = f"the PIL target stopped {when}: QEMU exit code {code} ({meaning})" + (
            f": {console[-1500:]}" if console else ""
        )
        if code == 3:
            fault = re.search(r"cdrloa m4: ([^(\n]+?) \(([^)\n]*)\)", console)
            what = f"{fault.group(1)} ({fault.group(2)})" if fault else "fault"
            raise PilFault(
                f"the PIL target took a fault {when}: {what}, exit code 3", code, console
            )
        if code == 4:
            raise PilStackOverflow(message, code, console)
        raise PilExited(message, code, console)

    def _garbled(self, what: str) -> None:
        self._kill()
        raise PilError(
            f"the PIL target's reply is not the protocol's ({what}); QEMU killed"
            f"{self._console_suffix()}"
        )

    def _kill(self) -> None:
        self._closed = True
        if self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait()

    # ---- life cycle ----------------------------------------------------------------------------

    @property
    def pid(self) -> int:
        """QEMU's process id."""
        return self._proc.pid

    @property
    def console(self) -> str:
        """What the target wrote on its semihosting console (QEMU's stderr) so far."""
        return self._console_text()

    @property
    def exit_code(self) -> int | None:
        """QEMU's exit status once it has stopped (None while it runs)."""
        return self._proc.poll()

    def close(self) -> int | None:
        """Quits the firmware (exit 0) and waits for QEMU; returns its exit status."""
        if not self._closed and self._proc.poll() is None:
            self._closed = True
            try:
                self._proc.stdin.write(HEADER.pack(MAGIC, ord("Q"), 0, 0))
                self._proc.stdin.close()  # end of input: the firmware exits even if 'Q' is lost
            except OSError:
                pass
            try:
                self._proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._kill()
        self._closed = True
        self._finalizer()
        return self._proc.returncode

    def __enter__(self) -> PilTarget:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _shutdown(proc: subprocess.Popen, console) -> None:
    """Finalizer: QEMU must not outlive its PilTarget."""
    if proc.poll() is None:
        try:
            proc.stdin.close()
            proc.wait(timeout=5)
        except (OSError, subprocess.TimeoutExpired):
            proc.kill()
            proc.wait()
    for stream in (proc.stdin, proc.stdout):
        try:
            stream.close()
        except OSError:
            pass
    console.close()


@dataclass
class Replay:
    """One episode's replies: actions (T,), taus (T, 2), instructions (T,)."""

    actions: np.ndarray
    taus: np.ndarray
    instructions: np.ndarray


def replay_episodes(
    target: PilTarget, episodes: Sequence[np.ndarray], lanes: int | None = None
) -> list[Replay]:
    """Runs recorded sensor sequences (one (T_i, sensors) array per episode) on the target,
    interleaved over ``lanes`` lanes (default: all the image has): each round trip steps
    every busy lane once, and a lane that finishes an episode starts the next with a reset.
    Returns one :class:`Replay` per episode, in order."""
    lanes = min(lanes or target.info.lanes, target.info.lanes)
    queue = list(range(len(episodes)))[::-1]
    busy: dict[int, tuple[int, int]] = {}  # lane -> (episode, next step)
    results = [
        Replay(np.zeros(len(e), np.int64), np.zeros((len(e), 2)), np.zeros(len(e), np.int64))
        for e in episodes
    ]
    for lane in range(lanes):
        while queue and len(episodes[queue[-1]]) == 0:
            queue.pop()
        if queue:
            busy[lane] = (queue.pop(), 0)
    while busy:
        order = sorted(busy)
        sensors = np.stack([episodes[busy[lane][0]][busy[lane][1]] for lane in order])
        resets = [busy[lane][1] == 0 for lane in order]
        out = target.step_many(order, sensors, resets)
        for i, lane in enumerate(order):
            episode, t = busy[lane]
            r = results[episode]
            r.actions[t], r.taus[t], r.instructions[t] = (
                out.actions[i],
                out.taus[i],
                out.instructions[i],
            )
            if t + 1 < len(episodes[episode]):
                busy[lane] = (episode, t + 1)
            else:
                del busy[lane]
                while queue and len(episodes[queue[-1]]) == 0:
                    queue.pop()
                if queue:
                    busy[lane] = (queue.pop(), 0)
    return results
