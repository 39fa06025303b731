"""Processor-in-the-loop validation: the exported C policy on the emulated Cortex-M4F (QEMU's
``mps2-an386``, the embedded kit's PIL image) closed with the vessel FMU on the host.

``cdrloa validate --pil qemu-m4 --policy-dir DIR`` takes an export folder (``DIR/policy.onnx``
and ``DIR/c/``, what ``cdrloa export`` writes): the image is built from ``DIR/c/`` by the kit
(``cdrloa.export.pil.build_image``, in a temporary folder, ~2 s) and must hold the policy of
``DIR/policy.onnx`` (its ONNX hash). Each process that runs episodes (this one, or each worker
of ``--workers``) starts one QEMU and keeps it for all its episodes; the episodes of a batch are
the target's *lanes* (independent policy states, reset per episode, never QEMU), and one round
trip carries one control step of every lane: the raw sensors (measured on the host exactly as
for ``--policy``, delay, latency and noise included) go in, the action, tau_u and tau_r come
out. The target stacks the frames and integrates the thrust itself; the host only applies the
commands to the plant. So the episodes are ``--policy``'s (onnxruntime on ``DIR/policy.onnx``)
step for step when the C computes the same actions, which ``tests/test_validate_pil.py`` checks.

Cost on the target: every reply carries the guest instructions of that ``cdrloa_policy_step``
call, counted under QEMU's ``-icount shift=0`` at a resolution of 40 instructions (one SysTick
tick). ``instruction_stats`` gives their min / median / max over a validation and a time at
``CLOCK_HZ`` -- an **estimate**: QEMU counts instructions, not cycles, and is not cycle-accurate
(a real M4F spends more than one cycle on many instructions: flash wait states, loads, the
soft-float ``double`` routines), so the estimate is a lower bound.

Errors are one line each and map onto the validator's exit codes: a missing cross compiler or
QEMU, a missing or incomplete export folder, or an image that does not fit the kit (its stack
check) is bad input (exit 2, raised by the caller as ``ValidationInputError``); a fault, a stack
overflow, a stopped or silent target during the run is a failure (``PilRunError``: exit 1).
"""

from __future__ import annotations

import re
import shutil
import tempfile
from pathlib import Path

import numpy as np

from ..cosim.trace import EpisodeTrace
from ..export.pil import (
    INSTRUCTIONS_RESOLUTION,
    QEMU,
    TOOLCHAIN_HINT,
    PilError,
    PilTarget,
    build_image,
)

PIL_TARGETS = ("qemu-m4",)  # the kit's Cortex-M4F image under qemu-system-arm
CLOCK_HZ = 168e6  # the clock of the time estimate (an STM32F4-class Cortex-M4F)
MAX_LANES = 64  # the kit's PIL image holds at most this many lane states (its RAM)
POLICY_CONFIG = "cdrloa_policy_config.h"
_SHA = re.compile(r'#define CDRLOA_POLICY_ONNX_SHA256 "([0-9a-f]{64})"')


class PilRunError(RuntimeError):
    """The PIL target failed during a validation (fault, stack overflow, stopped, no reply);
    one line naming the problem."""


class PilSetupError(ValueError):
    """The PIL validation cannot start (toolchain, export folder, image); one line."""


def one_line(exc: BaseException, limit: int = 400) -> str:
    """The first line of an error's message, at most ``limit`` characters (QEMU's console and
    make's output follow in the full text)."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return text if len(text) <= limit else text[: limit - 1] + "…"


def export_files(policy_dir: str | Path) -> tuple[Path, Path, str]:
    """(policy.onnx, c/, the ONNX hash the C was generated from) of an export folder."""
    folder = Path(policy_dir)
    if not folder.is_dir():
        raise PilSetupError(
            f"--policy-dir {folder}: no such folder (an export folder of "
            "`cdrloa export`, with policy.onnx and c/)"
        )
    onnx_path, c_dir = folder / "policy.onnx", folder / "c"
    config = c_dir / POLICY_CONFIG
    for needed, what in ((onnx_path, "policy.onnx"), (config, f"c/{POLICY_CONFIG}")):
        if not needed.is_file():
            raise PilSetupError(
                f"--policy-dir {folder} has no {what}: export the C too "
                "(`cdrloa export RUN --out DIR`, without --no-c)"
            )
    found = _SHA.search(config.read_text(errors="replace"))
    if found is None:
        raise PilSetupError(f"--policy-dir {folder}: c/{POLICY_CONFIG} names no ONNX hash")
    return onnx_path, c_dir, found.group(1)


def check_toolchain(qemu: str = QEMU) -> None:
    for tool in ("make", "arm-none-eabi-gcc", qemu):
        if shutil.which(tool) is None:
            raise PilSetupError(f"--pil: {tool} not found: {TOOLCHAIN_HINT}")


def build(c_dir: Path, lanes: int, cflags: str = "") -> tuple[Path, Path]:
    """The PIL image of ``c_dir`` with ``lanes`` lanes, built in a new temporary folder;
    returns (image, that folder: the caller removes it). ``cflags``: a test hook (tests)."""
    folder = Path(tempfile.mkdtemp(prefix="cdrloa-pil-"))
    try:
        image = build_image(c_dir, folder, lanes=lanes, cflags=cflags)
    except PilError as exc:
        shutil.rmtree(folder, ignore_errors=True)
        raise PilSetupError(f"--pil: {one_line(exc)}") from None
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    return image, folder


class PilController:
    """A ``closed_loop.SensorController`` on one QEMU running the PIL image: lane i of a batch
    is the target's lane i, reset at its episode's first step."""

    def __init__(
        self,
        image: str | Path,
        onnx_sha256: str | None,
        *,
        n_sensors: int,
        allow_test_hooks: bool = False,
        timeout: float = 60.0,
    ):
        try:
            self.target = PilTarget(
                image, onnx_sha256=onnx_sha256, allow_test_hooks=allow_test_hooks, timeout=timeout
            )
        except PilError as exc:
            raise PilRunError(f"the PIL target did not start: {one_line(exc)}") from None
        info = self.target.info
        if info.sensors != n_sensors:
            self.close()
            raise PilRunError(f"the PIL image takes {info.sensors} sensors, the policy {n_sensors}")
        self.lanes = info.lanes
        self._resets = np.zeros(0, bool)

    def start(self, n: int) -> None:
        if n > self.lanes:
            raise ValueError(f"a batch of {n} episodes needs {n} lanes; the image has {self.lanes}")
        self._resets = np.ones(n, bool)

    def step(self, sensors: np.ndarray):
        n = len(sensors)
        try:
            out = self.target.step_many(np.arange(n), sensors, resets=self._resets[:n])
        except PilError as exc:
            raise PilRunError(one_line(exc)) from None
        self._resets[:] = False
        bad = np.flatnonzero(out.actions < 0)
        if bad.size:
            raise PilRunError(
                f"the PIL target refused a non-finite sensor value in lane {int(bad[0])} "
                f"(sensors {sensors[bad[0]].tolist()})"
            )
        return out.actions, out.taus, out.instructions

    def close(self) -> None:
        """Quits the firmware and waits for QEMU (a target that failed is already stopped)."""
        self.target.close()


def instruction_stats(traces: list[EpisodeTrace], clock_hz: float = CLOCK_HZ) -> dict | None:
    """Instructions per control step over every step of ``traces`` (None without PIL traces):
    min / median / max, and each as milliseconds at ``clock_hz`` if every instruction took one
    cycle -- an estimate, labelled so."""
    counts = [t.instructions for t in traces if t.instructions is not None]
    if not counts:
        return None
    values = np.concatenate(counts)
    if values.size == 0:
        return None
    low, mid, high = int(values.min()), float(np.median(values)), int(values.max())
    return {
        "steps": int(values.size),
        "min": low,
        "median": mid,
        "max": high,
        "resolution": INSTRUCTIONS_RESOLUTION,
        "clock_hz": clock_hz,
        "estimate_ms": {
            "min": 1e3 * low / clock_hz,
            "median": 1e3 * mid / clock_hz,
            "max": 1e3 * high / clock_hz,
        },
        "note": (
            "guest instructions of cdrloa_policy_step counted by QEMU -icount shift=0 "
            f"(resolution {INSTRUCTIONS_RESOLUTION}); the times assume one instruction per "
            f"cycle at {clock_hz / 1e6:g} MHz: an estimate and a lower bound, QEMU is not "
            "cycle-accurate"
        ),
    }


__all__ = [
    "CLOCK_HZ",
    "MAX_LANES",
    "PIL_TARGETS",
    "PilController",
    "PilRunError",
    "PilSetupError",
    "build",
    "check_toolchain",
    "export_files",
    "instruction_stats",
    "one_line",
]
