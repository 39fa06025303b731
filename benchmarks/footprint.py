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

Writes the "Footprint on Cortex-M4F" section of BENCHMARKS.md. Needs the cross toolchain
(`make embedded-toolchain`). Run: `python benchmarks/footprint.py [--no-write]`.
"""

from __future__ import annotations

import argparse
import bisect
import re
import shutil
import subprocess
import sys
import tempfile
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym

import cdrloa
from cdrloa.export import export
from cdrloa.export.recording import episode_header, record_episodes
from cdrloa.policy.onnx_policy import OnnxPolicy
from cdrloa.training.config import load_config

sys.path.insert(0, str(Path(__file__).parent))
from report import update_section  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
KIT = REPO / "export"
RUNS = {  # mode -> (run directory, scenario of the recorded episode, seed)
    "paper": (REPO / "research/results/reproduction/runs/basic/seed0", "paper", 0),
    "relative": (REPO / "research/results/generalisation/seed0", "random", 10000),
}
CROSS = "arm-none-eabi-"
M4_ARCH = ["-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16"]
QEMU = "qemu-system-arm -M mps2-an386 -nographic -semihosting-config enable=on,target=native"
FLASH_SECTIONS = (".text", ".rodata")
RAM_SECTIONS = (".data", ".bss")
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


# ---- sizes from the map file -------------------------------------------------------------------


def part_of(path: str, section: str) -> str:
    name = Path(path.split("(")[0]).name
    if name.startswith("cdrloa_qnet_"):
        return "network"
    if name == "cdrloa_policy.o":
        return "runtime"
    if name == "main.o":
        return "recording" if section.startswith(".rodata.cdrloa_episode_") else "harness main"
    if name == "startup.o":
        return "startup"
    if name == "libm.a":
        return "libm"
    if name == "libgcc.a":
        return "libgcc"
    if name.startswith(("libc", "libg", "librdimon")):
        return "newlib-nano + rdimon"
    return "linker fill"


def map_contributions(map_file: Path) -> dict[tuple[str, str], int]:
    """(part, output section) -> bytes, over the allocated output sections."""
    text = map_file.read_text()
    text = text[text.index("Linker script and memory map") :]
    entry = re.compile(r"^ (\S+)(?:\s+0x([0-9a-f]+)\s+0x([0-9a-f]+)(?:\s+(\S.*))?)?$")
    continued = re.compile(r"^\s+0x([0-9a-f]+)\s+0x([0-9a-f]+)\s+(\S.*)$")
    output = re.compile(r"^(\.\S+)")
    sizes: dict[tuple[str, str], int] = defaultdict(int)
    current, pending = None, None
    for line in map(str.rstrip, text.splitlines()):
        if m := output.match(line):
            current, pending = m.group(1), None
            continue
        if current is None or line.startswith(" *(") or line.startswith(" KEEP("):
            continue
        if (m := entry.match(line)) and not line.startswith("  "):
            name, size, path = m.group(1), m.group(3), m.group(4)
            if size is None:
                pending = name
                continue
            sizes[(part_of(path or "", name), current)] += int(size, 16)
            pending = None
        elif pending and (m := continued.match(line)):
            sizes[(part_of(m.group(3), pending), current)] += int(m.group(2), 16)
            pending = None
    return sizes


def section_sizes(elf: Path) -> dict[str, int]:
    out = {}
    for line in run([CROSS + "size", "-A", "-d", elf]).splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0].startswith(".") and parts[1].isdigit():
            out[parts[0]] = int(parts[1])
    return out


# ---- stack: call graph and frames --------------------------------------------------------------


@dataclass
class Function:
    name: str
    address: int
    frame: int = 0  # bytes: every push / vpush / sub sp / pre-indexed store to sp, added up
    calls: set[int] = field(default_factory=set)  # addresses of functions called or jumped to
    indirect: bool = False  # blx/bx through a register: callees unknown
    dynamic: bool = False  # sub sp by a register: frame size unknown


REGLIST = re.compile(r"\{([^}]*)\}")
CONDITIONAL_BRANCH = re.compile(r"b(eq|ne|cs|cc|hs|lo|mi|pl|vs|vc|hi|ls|ge|lt|gt|le)")
TARGET = re.compile(r"^([0-9a-f]+) <([^>+]+)(\+0x[0-9a-f]+)?>")


def _reglist_bytes(operands: str) -> int:
    m = REGLIST.search(operands)
    total = 0
    for item in m.group(1).split(",") if m else []:
        item = item.strip()
        width = 8 if item.startswith("d") else 4
        if "-" in item:
            lo, hi = (int(re.sub(r"\D", "", r)) for r in item.split("-"))
            total += width * (hi - lo + 1)
        elif item:
            total += width
    return total


def disassemble(elf: Path) -> dict[int, Function]:
    """Every function of the image with its frame and callees, from objdump -d."""
    functions: dict[int, Function] = {}
    order: list[Function] = []
    last: dict[int, tuple[str, str]] = {}
    header = re.compile(r"^([0-9a-f]+) <(.+)>:$")
    insn = re.compile(r"^\s+([0-9a-f]+):\s+(\S+)\s*(.*)$")
    branches: list[tuple[Function, int]] = []
    fn = None
    for line in run([CROSS + "objdump", "-d", "--no-show-raw-insn", elf]).splitlines():
        if m := header.match(line):
            fn = Function(m.group(2), int(m.group(1), 16))
            functions[fn.address] = fn
            order.append(fn)
            continue
        if fn is None or not (m := insn.match(line)):
            continue
        op, args = m.group(2), m.group(3).split(";")[0].split("@")[0].strip()
        if op.startswith(".") or op == "nop":  # literal pool data, alignment padding
            continue
        last[fn.address] = (op, args)
        base = op.split(".")[0]
        if base in ("push", "vpush") or (base in ("stmdb", "vstmdb") and args.startswith("sp!")):
            fn.frame += _reglist_bytes(args)
        elif base in ("sub", "subw") and re.match(r"sp, (sp, )?#", args):
            fn.frame += int(args.rsplit("#", 1)[1], 0)
        elif base in ("sub", "subw") and args.startswith("sp,"):
            fn.dynamic = True
        elif base in ("str", "strd") and (pre := re.search(r"\[sp, #-(\d+)\]!", args)):
            fn.frame += int(pre.group(1))
        elif base in ("bl", "blx", "b") or CONDITIONAL_BRANCH.fullmatch(base):
            if t := TARGET.match(args):
                branches.append((fn, int(t.group(1), 16)))
            elif base in ("blx",):
                fn.indirect = True
        elif base == "bx" and args != "lr":
            fn.indirect = True
    starts = sorted(functions)
    for fn, target in branches:  # calls, tail calls, jumps into another function's code
        owner = functions[starts[bisect.bisect_right(starts, target) - 1]]
        if owner is not fn:
            fn.calls.add(owner.address)
    for fn, following in zip(order[:-1], order[1:], strict=True):  # falling into the next one
        op, args = last.get(fn.address, ("b", ""))
        base = op.split(".")[0]
        ends = base in ("b", "bx", "udf") or (base in ("pop", "ldmia", "ldm") and "pc" in args)
        ends = ends or (base == "ldr" and args.startswith("pc"))
        if not ends:
            fn.calls.add(following.address)
    return functions


def read_callgraph_info(ci_files: list[Path]) -> tuple[dict[str, int], dict[str, set[str]]]:
    """-fcallgraph-info=su: frame sizes and callee names of the compiled functions."""
    frames, calls = {}, defaultdict(set)
    node = re.compile(r'node: \{ title: "([^"]+)" label: "[^"]*\\n(\d+) bytes \(([^)]*)\)')
    edge = re.compile(r'edge: \{ sourcename: "([^"]+)" targetname: "([^"]+)"')
    for ci in ci_files:
        text = ci.read_text()
        for name, size, _kind in node.findall(text):
            frames[name] = int(size)
        for source, target in edge.findall(text):
            calls[source].add(target)
    return frames, calls


def symbol_addresses(elf: Path) -> dict[str, int]:
    out = {}
    for line in run([CROSS + "nm", elf]).splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[1] in "tTwW":
            out[parts[2]] = int(parts[0], 16) & ~1
    return out


@dataclass
class Chain:
    bytes: int
    path: list[tuple[str, int]]  # (function, frame) from the root down
    unbounded: list[str]  # functions on some path with indirect calls / dynamic frames
    agree: tuple[int, int] = (0, 0)  # compiled functions whose disassembled frame = GCC's, of


def worst_chain(root: str, elf: Path, ci_files: list[Path]) -> Chain:
    functions = disassemble(elf)
    addresses = symbol_addresses(elf)
    ci_frames, ci_calls = read_callgraph_info(ci_files)
    for name, callees in ci_calls.items():  # GCC's call graph for the compiled code, too
        if name in addresses and addresses[name] in functions:
            fn = functions[addresses[name]]
            fn.calls |= {addresses[c] for c in callees if addresses.get(c) in functions}
    agree = [0, 0]
    for name, frame in ci_frames.items():  # GCC's own frame sizes where it has them
        if name in addresses and addresses[name] in functions:
            fn = functions[addresses[name]]
            agree[0] += fn.frame == frame  # checks the disassembly's count of the library's
            agree[1] += 1
            fn.frame = frame
    memo: dict[int, Chain] = {}

    def visit(address: int, active: frozenset) -> Chain:
        fn = functions[address]
        if address in active:
            return Chain(0, [], [f"{fn.name} (recursion)"])
        if address in memo:
            return memo[address]
        unbounded = [fn.name] if fn.indirect or fn.dynamic else []
        best = Chain(0, [], [])
        for callee in sorted(fn.calls):
            sub = visit(callee, active | {address})
            unbounded += sub.unbounded
            if sub.bytes > best.bytes:
                best = sub
        memo[address] = Chain(fn.frame + best.bytes, [(fn.name, fn.frame), *best.path], unbounded)
        return memo[address]

    chain = visit(addresses[root], frozenset())
    chain.agree = (agree[0], agree[1])
    return chain


def largest_frame(su_files: list[Path]) -> tuple[str, int]:
    best = ("", -1)
    for su in su_files:
        for line in su.read_text().splitlines():
            where, size, _kind = line.rsplit("\t", 2)
            if int(size) > best[1]:
                best = (where.rsplit(":", 1)[-1], int(size))
    return best


def reached_library_code(root: str, elf: Path) -> dict[str, int]:
    """part -> code bytes of the library functions reachable from root (by the call graph)."""
    functions = disassemble(elf)
    addresses = symbol_addresses(elf)
    sizes = {}
    for line in run([CROSS + "nm", "-S", elf]).splitlines():
        parts = line.split()
        if len(parts) == 4 and parts[2] in "tTwW":
            sizes[int(parts[0], 16) & ~1] = int(parts[1], 16)
    seen, todo = set(), [addresses[root]]
    while todo:
        a = todo.pop()
        if a not in seen:
            seen.add(a)
            todo += functions[a].calls
    owner = library_owner(elf)
    out: dict[str, int] = defaultdict(int)
    for a in seen:
        part = owner.get(functions[a].name)
        if part in ("libm", "libgcc", "newlib-nano + rdimon"):
            out[part] += sizes.get(a, 0)
    return dict(out)


def library_owner(elf: Path) -> dict[str, str]:
    """function name -> part, from the map file's .text input sections and their symbols."""
    text = elf.with_suffix(".map").read_text()
    text = text[text.index("Linker script and memory map") :]
    owner, current = {}, None
    for line in text.splitlines():
        if m := re.match(r"^\s+0x[0-9a-f]+\s+0x[0-9a-f]+\s+(\S.*)$", line) or re.match(
            r"^ \.text\S*\s+0x[0-9a-f]+\s+0x[0-9a-f]+\s+(\S.*)$", line
        ):
            current = part_of(m.group(1), "")
        elif (m := re.match(r"^\s+0x[0-9a-f]+\s+([A-Za-z_]\w*)$", line)) and current:
            owner[m.group(1)] = current
    return owner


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
