"""The embedded kit's figures of one export, for ``export.json`` and the export's ``README.md``:
flash, RAM, worst stack and instructions per control step on the emulated Cortex-M4F of the
exported C, built into the kit's PIL image (``cdrloa.export.pil.build_image``) and measured by
``cdrloa.export.footprint.kit_footprint``.

Without the embedded toolchain (or outside a checkout, where the kit is not) the figures are
"not measured" with the reason, and the export goes on: they describe the target, not the
policy. The instruction counts come from seeded synthetic sensor sequences within each sensor's
typical range (the network is dense: its instruction count hardly depends on the values); QEMU
counts instructions, not cycles, and the time at 168 MHz is an estimate.
"""

from __future__ import annotations

import math
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from ..policy.metadata import PolicyMetadata

CLOCK_HZ = 168e6  # the stated clock of the time estimate (a Cortex-M4F at 168 MHz)
EPISODES, STEPS = 4, 50  # synthetic sensor sequences run on the target
NOT_MEASURED = "not measured: run make embedded-toolchain"


def synthetic_sensors(metadata: PolicyMetadata, episodes: int = EPISODES) -> list[np.ndarray]:
    """Seeded sensor sequences (episodes x (STEPS, n_sensors)) within typical ranges."""
    rng = np.random.default_rng(0)
    ranges = {
        "sigma": (0.0, 1.0),
        "x": (-10.0, 10.0),
        "y": (-10.0, 10.0),
        "psi": (-math.pi, math.pi),
        "u": (-1.0, 1.0),
        "v": (-0.5, 0.5),
        "r": (-1.0, 1.0),
        "goal_distance": (0.0, 15.0),
        "goal_bearing": (-math.pi, math.pi),
    }
    low, high = np.array(
        [
            (0.0, metadata.sonar_range) if name.startswith("range_") else ranges[name]
            for name in metadata.sensors
        ]
    ).T
    out = []
    for _ in range(episodes):
        values = rng.uniform(low, high, (STEPS, len(metadata.sensors)))
        if "sigma" in metadata.sensors:
            k = metadata.sensors.index("sigma")
            values[:, k] = np.round(values[:, k])
        out.append(values)
    return out


def kit_figures(c_dir: Path, metadata: PolicyMetadata) -> dict[str, Any]:
    """``{"measured": True, ...figures}`` or ``{"measured": False, "reason": ...}``."""
    from .footprint import FootprintError, kit_footprint
    from .pil import PilBuildError, PilError, PilToolchainError, build_image

    for tool in ("make", "arm-none-eabi-gcc", "arm-none-eabi-objdump", "qemu-system-arm"):
        if shutil.which(tool) is None:
            return {"measured": False, "reason": f"{NOT_MEASURED} ({tool} not found)"}
    build = Path(tempfile.mkdtemp(prefix="cdrloa-kit-"))
    try:
        image = build_image(c_dir, build)
        figures = kit_footprint(image, sensors=synthetic_sensors(metadata), lanes=EPISODES)
    except PilToolchainError as exc:
        return {"measured": False, "reason": f"{NOT_MEASURED} ({exc})"}
    except PilBuildError as exc:  # e.g. the kit's stack check refused the image
        return {"measured": False, "reason": f"the embedded kit refused the image: {exc}"}
    except (PilError, FootprintError, OSError, subprocess.SubprocessError) as exc:
        return {"measured": False, "reason": f"not measured: {exc}"}
    finally:
        shutil.rmtree(build, ignore_errors=True)
    result = figures.as_dict()
    result.pop("image", None)
    stats = figures.instructions
    result["instructions"]["source"] = (
        f"{stats.steps} steps of {EPISODES} seeded synthetic sensor sequences, QEMU -icount "
        "shift=0: instructions, not cycles"
    )
    result["estimate_ms_per_step"] = {
        "clock_hz": CLOCK_HZ,
        "median": stats.estimate_ms(CLOCK_HZ),
        "max": stats.estimate_ms(CLOCK_HZ, "max"),
        "note": "an estimate: one cycle per instruction (a lower bound); QEMU is not "
        "cycle-accurate",
    }
    return {"measured": True, "target": "Cortex-M4F (mps2-an386 under qemu-system-arm)", **result}


def readme(metadata: PolicyMetadata, figures: dict[str, Any] | None, files: list[str]) -> str:
    """The export's README.md: what the folder holds and the kit's figures."""
    lines = [
        f"# Exported policy: {metadata.run_name}",
        "",
        f"Contract {metadata.format} (`docs/contract.md` of cdrloa; JSON Schema "
        "`cdrloa/policy/schema/policy-metadata.schema.json`): `policy.onnx` carries it in its "
        "metadata_props.",
        "",
        f"- observation: {metadata.obs_mode}, {metadata.frames} frames x "
        f"{len(metadata.features)} features; {metadata.n_actions} actions",
        f"- control interval {metadata.control_interval:g} s, {metadata.episode_steps} steps "
        f"per episode, goal tolerance {metadata.goal_tolerance:g} m",
        "",
        "Files: " + ", ".join(f"`{f}`" for f in files) + ", `export.json` (hashes, checks).",
        "",
        "## On the embedded target",
        "",
    ]
    if figures is None:
        lines.append("No C generated (`--no-c`): nothing built for the target.")
    elif not figures["measured"]:
        lines.append(figures["reason"] + ".")
    else:
        ins, est = figures["instructions"], figures["estimate_ms_per_step"]
        lines += [
            f"The exported C in the embedded kit's PIL image, {figures['target']}:",
            "",
            "| figure | value |",
            "|---|---|",
            f"| policy flash (network + runtime, .text + .rodata) | {figures['policy_flash']} B "
            f"({figures['network_flash']} + {figures['runtime_flash']}) |",
            f"| library code reached (libm, libgcc, libc) | {figures['library_flash']} B |",
            f"| policy static RAM | {figures['policy_ram']} B (state: "
            f"{figures['state_bytes']} B, the caller's) |",
            f"| worst stack of cdrloa_policy_step | {figures['policy_stack']} B "
            f"(reserved {figures['stack_reserved']} B) |",
            f"| whole image: flash, RAM | {figures['image_flash']} B, {figures['image_ram']} B |",
            f"| instructions per control step (min / median / max) | {ins['min']} / "
            f"{ins['median']:g} / {ins['max']} |",
            f"| time per step at {est['clock_hz'] / 1e6:g} MHz, ESTIMATE | "
            f"{est['median']:.3f} ms median, {est['max']:.3f} ms max |",
            "",
            f"Instructions: {ins['source']} (resolution {ins['resolution']}). The time is "
            f"{est['note']}.",
        ]
    return "\n".join(lines) + "\n"
