"""Flash, RAM, stack and instruction figures of an exported policy built by the embedded kit,
for ``export.json`` and the export's README.

:func:`kit_footprint` takes a linked kit image (``make -C export pil`` -> ``build/pil/pil.elf``,
or the harness ``build/m4/harness.elf``) with its map file beside it (``pil.map`` /
``harness.map``) and the ``.ci`` files of its objects, and returns the figures the kit's own
``export/image_footprint.py`` computes (the code that refuses an image whose stack does not fit
and that ``benchmarks/footprint.py`` tabulates): the policy's flash (network + runtime,
``.text`` + ``.rodata``, from the map file), its static RAM, the library code it reaches, the
image's totals, the reserved heap and stack, and the worst call chain from
``cdrloa_policy_step`` and from ``Reset_Handler``. Given recorded sensor sequences and a PIL
image it also runs them on the emulated target (``cdrloa.export.pil``) for the instructions
per ``cdrloa_policy_step``: min / median / max, **instructions, not cycles** (QEMU's
``-icount shift=0``, resolution 40); :meth:`InstructionStats.estimate_ms` turns them into a
time at a stated clock, an estimate only.

Needs the cross toolchain's binutils (``arm-none-eabi-objdump``, ``nm``, ``size``) and, for the
instructions, ``qemu-system-arm`` (``make embedded-toolchain``).
"""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

KIT_DIR = Path(__file__).resolve().parents[2] / "export"  # the embedded kit, in a checkout
RESOLUTION = 40  # instructions per SysTick tick under -icount shift=0 (export/README.md)


class FootprintError(RuntimeError):
    """The image, its map or .ci files, the kit or a tool is missing."""


@dataclass(frozen=True)
class InstructionStats:
    """Instructions per ``cdrloa_policy_step`` on the emulated Cortex-M4F (not cycles)."""

    steps: int
    min: int
    median: float
    max: int
    resolution: int = RESOLUTION

    @classmethod
    def of(cls, instructions: np.ndarray) -> InstructionStats:
        values = np.asarray(instructions, dtype=np.int64).reshape(-1)
        if values.size == 0:
            raise ValueError("no instruction counts")
        return cls(int(values.size), int(values.min()), float(np.median(values)), int(values.max()))

    def estimate_ms(self, clock_hz: float = 168e6, which: str = "median") -> float:
        """An ESTIMATE: ms per step at ``clock_hz`` if every instruction took one cycle (a
        lower bound for a real Cortex-M4F, which needs more cycles for many instructions)."""
        return float(getattr(self, which)) / clock_hz * 1e3


@dataclass(frozen=True)
class KitFootprint:
    """Bytes, from the linked image; ``instructions`` only when sensors were run."""

    image: str
    policy_flash: int  # network + runtime: .text + .rodata
    network_flash: int
    runtime_flash: int
    policy_ram: int  # .data + .bss of the policy objects (0: the state is the caller's)
    library_flash: int  # libm / libgcc / libc code reachable from cdrloa_policy_step
    image_flash: int  # the whole image: .text + .rodata
    image_ram: int  # the whole image: .data + .bss
    heap_reserved: int
    stack_reserved: int  # __StackTop - __StackLimit (STACK_SIZE)
    policy_stack: int  # worst call chain from cdrloa_policy_step
    program_stack: int  # worst call chain from Reset_Handler (startup, main, the policy)
    state_bytes: int | None = None  # sizeof(cdrloa_policy_state), from the PIL image's hello
    instructions: InstructionStats | None = None

    def as_dict(self) -> dict:
        """JSON-ready, for export.json: every size in bytes, instructions as counted."""
        return asdict(self)


@lru_cache(maxsize=2)
def _kit_module(kit_dir: str):
    path = Path(kit_dir) / "image_footprint.py"
    if not path.is_file():
        raise FootprintError(f"{path} not found: the embedded kit (export/ of a cdrloa checkout)")
    name = "_cdrloa_image_footprint"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # its dataclasses look their module up while it loads
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    return module


def kit_footprint(
    image: str | Path,
    *,
    ci_dir: str | Path | None = None,
    sensors: Sequence[np.ndarray] | None = None,
    lanes: int | None = None,
    kit_dir: str | Path = KIT_DIR,
) -> KitFootprint:
    """The figures of a kit image (its map file next to it, ``<image>.map``; the ``.ci``
    files under ``ci_dir``, default the image's folder). ``sensors``: recorded episodes, one
    (T, n_sensors) float64 array each, run on a PIL image (interleaved over ``lanes``) for the
    instruction counts and the state size."""
    kit = _kit_module(str(Path(kit_dir).resolve()))
    image = Path(image)
    if not image.is_file():
        raise FootprintError(f"{image}: no such image")
    try:
        figures = kit.report(image, kit.ci_files_under(Path(ci_dir) if ci_dir else image.parent))
    except kit.ImageError as error:
        raise FootprintError(str(error)) from None
    names = (
        "policy_flash",
        "network_flash",
        "runtime_flash",
        "policy_ram",
        "library_flash",
        "image_flash",
        "image_ram",
        "heap_reserved",
        "stack_reserved",
        "policy_stack",
        "program_stack",
    )
    values = {name: int(figures[name]) for name in names}
    if sensors is None:
        return KitFootprint(str(image), **values)
    from .pil import PilTarget, replay_episodes  # QEMU only when asked for

    with PilTarget(image) as target:
        replays = replay_episodes(target, list(sensors), lanes=lanes)
        state_bytes = target.info.state_bytes
    counts = np.concatenate([r.instructions for r in replays])
    return KitFootprint(
        str(image), **values, state_bytes=state_bytes, instructions=InstructionStats.of(counts)
    )
