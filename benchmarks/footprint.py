"""Memory footprint of an exported policy on a Cortex-M4F, from the image export/Makefile builds.

For the committed paper-mode run (research/results/reproduction/runs/basic/seed0) and
relative-mode run (research/results/generalisation/seed0): export it, record one closed-loop
episode, build the QEMU mps2-an386 harness (`make -C export m4`: -O2, hard-float FPv4-SP,
newlib-nano, --gc-sections) and report

- flash (.text + .rodata) and RAM (.data + .bss) of the policy alone - the network and runtime
  objects, as linked (from the map file) - plus the libm/libgcc code the policy calls, and of
  the whole harness image by contributor;
- stack: the largest single frame (per-function maximum from the -fstack-usage .su files) and
  the worst call chain from cdrloa_policy_step: a sum over the call graph, -fcallgraph-info=su
  (.ci) for the compiled objects plus the disassembled image for the library functions they
  call (libm, libgcc, memcpy...), whose frames no .su file gives. Each frame counted is
  every push / vpush / sub sp of the function added up, so the chain is an upper bound;
- the stack high-water mark the image measured under QEMU (startup.c paints the stack) for the
  whole program, startup and printf included, as a cross-check when qemu-system-arm is there.

The map-file and call-graph code is the kit's own (export/image_footprint.py, standard library
only): the same code refuses at build time an image whose stack does not fit.

Writes the "Footprint on Cortex-M4F" section of BENCHMARKS.md. Needs the cross toolchain
(`make embedded-toolchain`). Run: `python benchmarks/footprint.py [--no-write]`.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym

import cdrloa
from cdrloa.export import export
from cdrloa.export.recording import episode_header, record_episodes
from cdrloa.policy.onnx_policy import OnnxPolicy
from cdrloa.training.config import load_config

REPO = Path(__file__).resolve().parent.parent
KIT = REPO / "export"
sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(KIT))  # the kit's own stack and size code, shared with its stack check
from image_footprint import (  # noqa: E402
    FLASH_SECTIONS,
    RAM_SECTIONS,
    Chain,
    largest_frame,
    map_contributions,
    reached_library_code,
    section_sizes,
    worst_chain,
)
from report import update_section  # noqa: E402

RUNS = {  # mode -> (run directory, scenario of the recorded episode, seed)
    "paper": (REPO / "research/results/reproduction/runs/basic/seed0", "paper", 0),
    "relative": (REPO / "research/results/generalisation/seed0", "random", 10000),
}
CROSS = "arm-none-eabi-"
M4_ARCH = ["-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16"]
QEMU = "qemu-system-arm -M mps2-an386 -nographic -semihosting-config enable=on,target=native"
PART_ORDER = (
    "network",
    "runtime",
    "harness main",
    "recording",
    "startup",
    "libm",
    "libgcc",
    "newlib-nano + rdimon",
    "linker fill",
)


def run(cmd: list[str], **kwargs) -> str:
    result = subprocess.run(cmd, capture_output=True, text=True, **kwargs)
    if result.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, cmd))} failed:\n{result.stdout}\n{result.stderr}")
    return result.stdout


# ---- building and measuring --------------------------------------------------------------------


@dataclass
class Footprint:
    mode: str
    network: str
    steps: int
    parts: dict[tuple[str, str], int]
    sections: dict[str, int]
    state_bytes: int
    frame: tuple[str, int]
    chain: Chain
    library: dict[str, int]
    program_chain: Chain  # from cdrloa_m4_start: main, the policy, stdio (indirect calls skipped)
    measured_stack: int | None
    measured_heap: int | None
    qemu_summary: str


def state_size(c_dir: Path, work: Path) -> int:
    probe = work / "state_size.c"
    probe.write_text(
        '#include "cdrloa_policy.h"\nchar cdrloa_state_bytes[sizeof(cdrloa_policy_state)];\n'
    )
    obj = work / "state_size.o"
    run([CROSS + "gcc", *M4_ARCH, "-std=c99", f"-I{c_dir}", "-c", probe, "-o", obj])
    for line in run([CROSS + "nm", "-S", obj]).split("\n"):
        if line.endswith(" cdrloa_state_bytes"):
            return int(line.split()[1], 16)
    raise SystemExit("could not size cdrloa_policy_state")


def measure(mode: str, work: Path) -> Footprint:
    run_dir, scenario, seed = RUNS[mode]
    out = export(run_dir, work / "export", fmu_versions=()).out_dir
    settings = {**load_config(run_dir / "config.toml").env, "scenario": scenario}
    env = gym.make(cdrloa.ENV_ID, **settings)
    try:
        rec = record_episodes(env, OnnxPolicy(out / "policy.onnx"), [seed])
    finally:
        env.close()
    header = work / "episode.h"
    header.write_text(episode_header(rec))
    build = work / "build"
    make = ["make", "--no-print-directory", "-C", str(KIT), f"POLICY_DIR={out / 'c'}"]
    run([*make, f"EPISODE={header}", f"BUILD_DIR={build}", "m4"])
    m4 = build / "m4"
    elf = m4 / "harness.elf"
    measured, heap, summary = None, None, "not run (qemu-system-arm not found)"
    if shutil.which("qemu-system-arm"):
        result = subprocess.run(
            [*QEMU.split(), "-kernel", elf],
            capture_output=True,
            text=True,
            timeout=60,
            stdin=subprocess.DEVNULL,
        )
        if result.returncode != 0:
            raise SystemExit(f"QEMU run failed ({result.returncode}):\n{result.stdout}")
        if m := re.search(
            r"stack high-water mark (\d+) of \d+ bytes, heap used (\d+)", result.stdout
        ):
            measured, heap = int(m.group(1)), int(m.group(2))
        summary = next(line for line in result.stdout.splitlines() if "differ" in line)
    ci_files = sorted(m4.rglob("*.ci"))
    parts, sections = map_contributions(m4 / "harness.map"), section_sizes(elf)
    for section in (*FLASH_SECTIONS, *RAM_SECTIONS):  # the map accounts for every byte
        mapped = sum(size for (_, s), size in parts.items() if s == section)
        if mapped != sections.get(section, 0):
            raise SystemExit(f"{section}: the map file gives {mapped} B, size -A {sections}")
    return Footprint(
        mode=mode,
        network=next((out / "c").glob("cdrloa_qnet_*.c")).stem,
        steps=rec.steps,
        parts=parts,
        sections=sections,
        state_bytes=state_size(out / "c", work),
        frame=largest_frame(sorted((m4 / "policy").glob("*.su"))),
        chain=worst_chain("cdrloa_policy_step", elf, ci_files),
        library=reached_library_code("cdrloa_policy_step", elf),
        program_chain=worst_chain("cdrloa_m4_start", elf, ci_files),
        measured_stack=measured,
        measured_heap=heap,
        qemu_summary=summary,
    )


# ---- report ------------------------------------------------------------------------------------


def _sum(fp: Footprint, parts: tuple[str, ...], sections: tuple[str, ...]) -> int:
    return sum(fp.parts.get((p, s), 0) for p in parts for s in sections)


def kib(n: int) -> str:
    return f"{n:,} B ({n / 1024:.1f} KiB)" if n >= 1024 else f"{n:,} B"


def report(results: list[Footprint], toolchain: str) -> str:
    lines = [
        "## Footprint on Cortex-M4F (`python benchmarks/footprint.py`)",
        "",
        f"`make -C export m4` ({toolchain}; `-O2 -mcpu=cortex-m4 -mthumb -mfloat-abi=hard "
        "-mfpu=fpv4-sp-d16`, newlib-nano, `-ffunction-sections -fdata-sections "
        "-Wl,--gc-sections`) for the committed paper-mode run (`research/results/reproduction/runs/"
        "basic/seed0`) and relative-mode run (`research/results/generalisation/seed0`). Flash = "
        "`.text` + `.rodata`, RAM = `.data` + `.bss`, as linked (from the map file). The policy = "
        "the network (`cdrloa_qnet_<hash>.c`, weights as `const float` in `.rodata`) and the "
        "runtime (`cdrloa_policy.c`); it has no static RAM: its state is the caller's "
        "`cdrloa_policy_state`.",
        "",
        "| policy | network flash | runtime flash | policy flash | policy RAM | "
        "`cdrloa_policy_state` | library code it calls | largest stack frame | "
        "worst call chain from `cdrloa_policy_step` |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for fp in results:
        lib = sum(fp.library.values())
        lines.append(
            f"| {fp.mode} | {kib(_sum(fp, ('network',), FLASH_SECTIONS))} "
            f"| {kib(_sum(fp, ('runtime',), FLASH_SECTIONS))} "
            f"| **{kib(_sum(fp, ('network', 'runtime'), FLASH_SECTIONS))}** "
            f"| {_sum(fp, ('network', 'runtime'), RAM_SECTIONS)} B "
            f"| {fp.state_bytes} B | {kib(lib)} "
            f"| {fp.frame[1]:,} B (`{fp.frame[0]}`) | **{fp.chain.bytes:,} B** |"
        )
    lines += [
        "",
        "Library code it calls: the libm, libgcc (soft-float `double`) and libc functions "
        "(`memcpy`, `memmove`...) reachable from `cdrloa_policy_step` in the linked image, code "
        "bytes; part of the libm/libgcc/newlib rows below. Stack: the largest frame is the "
        "per-function maximum of the policy objects' `-fstack-usage` files (the network keeps "
        "its intermediate tensors on the stack). The worst call chain is a sum along the deepest "
        "path of the call graph: `-fcallgraph-info=su` for the compiled objects, the "
        "disassembled image for the library functions (each library frame = all its pushes and "
        "`sub sp` added up, an upper bound; this count equals GCC's for "
        f"{results[0].chain.agree[0]} of the {results[0].chain.agree[1]} compiled functions); "
        + (
            "no recursion, indirect call or variable-size frame on it."
            if not any(fp.chain.unbounded for fp in results)
            else f"unbounded parts: {sorted({u for fp in results for u in fp.chain.unbounded})}."
        )
        + " A caller adds its own frame; interrupts need their own margin.",
        "",
    ]
    for fp in results:
        path = " → ".join(f"`{name}` {frame}" for name, frame in fp.chain.path)
        lines.append(f"- {fp.mode}: {path} = {fp.chain.bytes:,} B")
    lines += [
        "",
        "Whole harness image (startup, the harness `main` with a recorded episode built in, "
        "newlib-nano `printf` over semihosting), flash / RAM per part:",
        "",
        "| part | " + " | ".join(f"{fp.mode} flash | {fp.mode} RAM" for fp in results) + " |",
        "|---|" + "---|---|" * len(results),
    ]
    for part in PART_ORDER:
        cells = []
        for fp in results:
            flash, ram = _sum(fp, (part,), FLASH_SECTIONS), _sum(fp, (part,), RAM_SECTIONS)
            cells += [f"{flash:,}", f"{ram:,}"]
        if any(c != "0" for c in cells):
            label = part if part != "recording" else "recording (episode.h)"
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
    totals = []
    for fp in results:
        totals += [
            f"**{sum(fp.sections.get(s, 0) for s in FLASH_SECTIONS):,}**",
            f"**{sum(fp.sections.get(s, 0) for s in RAM_SECTIONS):,}**",
        ]
    lines.append("| total (`size -A`) | " + " | ".join(totals) + " |")
    lines.append("")
    for fp in results:
        other = sum(fp.sections.get(s, 0) for s in (".ARM.exidx", ".init_array", ".fini_array"))
        lines.append(
            f"- {fp.mode} (`{fp.network}`, recording of {fp.steps} steps): the linker script "
            f"also reserves {kib(fp.sections.get('.heap', 0))} of heap and "
            f"{kib(fp.sections.get('.stack', 0))} of stack; {fp.sections.get('.data', 0)} B of "
            f"`.data` load image and {other} B of unwind/init tables sit in flash too. Measured "
            "stack high-water mark of the whole program under QEMU: "
            + (f"{fp.measured_stack:,} B" if fp.measured_stack is not None else "n/a")
            + f" (static sum `cdrloa_m4_start` → `main` → the policy's chain: "
            f"{fp.program_chain.bytes:,} B; newlib's stdio, reached through indirect calls, "
            f"is not in that sum); heap used: "
            + (f"{fp.measured_heap:,} B" if fp.measured_heap is not None else "n/a")
            + f" (newlib's stdio); QEMU run: {fp.qemu_summary}."
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--no-write", action="store_true", help="print only; leave BENCHMARKS.md")
    args = parser.parse_args()
    if shutil.which(CROSS + "gcc") is None:
        raise SystemExit("arm-none-eabi-gcc not found: run `make embedded-toolchain` (as root)")
    toolchain = run([CROSS + "gcc", "--version"]).splitlines()[0]
    results = []
    with tempfile.TemporaryDirectory(prefix="cdrloa-footprint-") as tmp:
        for mode in RUNS:
            work = Path(tmp) / mode
            work.mkdir()
            results.append(measure(mode, work))
    body = report(results, toolchain)
    print(body)
    if not args.no_write:
        update_section("footprint", body)


if __name__ == "__main__":
    main()
