"""Stack and size figures of a kit image (``make -C export m4`` / ``pil``), from the linked ELF,
its map file and GCC's ``-fcallgraph-info=su`` output. Standard library only, so the kit can
run it without cdrloa installed; ``benchmarks/footprint.py`` and ``cdrloa.export.footprint``
use the same code.

Stack: the worst call chain from a root function is a sum over the call graph,
``-fcallgraph-info=su`` (.ci) for the compiled objects plus the disassembled image
(``arm-none-eabi-objdump -d``) for the library functions they call (libm, libgcc, memcpy...),
whose frames no .ci file gives. Each disassembled frame counted is every push / vpush /
sub sp of the function added up, so a chain is an upper bound; GCC's frame replaces it where
GCC has one. Indirect calls (newlib's stdio) cannot be followed: a chain through them is a
lower bound, and is reported as such.

    python3 image_footprint.py check-stack ELF [--ci DIR]   the build-time stack check (make):
        exit 0 and one line when the worst chain from Reset_Handler fits the reserved stack
        (__StackTop - __StackLimit: STACK_SIZE), exit 1 naming both numbers when it does not
    python3 image_footprint.py report ELF [--ci DIR]        the figures as JSON (flash / RAM
        of the policy and of the image, stacks, library code the policy reaches)
DIR (default: the ELF's directory) is searched recursively for the .ci files. Tool prefix:
$CROSS (default arm-none-eabi-). Exit 2: a tool or file is missing.
"""

from __future__ import annotations

import argparse
import bisect
import copy
import json
import os
import re
import subprocess
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

CROSS = os.environ.get("CROSS", "arm-none-eabi-")
FLASH_SECTIONS = (".text", ".rodata")
RAM_SECTIONS = (".data", ".bss")
POLICY_ROOT = "cdrloa_policy_step"
PROGRAM_ROOT = "Reset_Handler"


class ImageError(RuntimeError):
    """A tool failed or a file is missing or unreadable."""


def run(cmd: list, **kwargs) -> str:
    try:
        result = subprocess.run(cmd, capture_output=True, text=True, **kwargs)
    except FileNotFoundError:
        raise ImageError(
            f"{cmd[0]} not found: install the cross toolchain (`make embedded-toolchain`)"
        ) from None
    if result.returncode != 0:
        raise ImageError(f"{' '.join(map(str, cmd))} failed:\n{result.stdout}\n{result.stderr}")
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
    if name == "pil.o":
        return "pil main"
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
    """Every function of the image with its frame and callees, from objdump -d (a fresh copy
    the caller may change; objdump runs once per image file)."""
    stat = Path(elf).stat()
    return copy.deepcopy(_disassemble(str(elf), stat.st_mtime_ns, stat.st_size))


@lru_cache(maxsize=4)
def _disassemble(elf: str, _mtime_ns: int, _size: int) -> dict[int, Function]:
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

    if root not in addresses or addresses[root] not in functions:
        raise ImageError(f"{elf}: no function {root!r} in the image")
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


# ---- the kit's checks and figures --------------------------------------------------------------


def symbol_values(elf: Path, *names: str) -> dict[str, int]:
    """Values of the named symbols (any type), e.g. the linker script's __StackTop."""
    wanted, out = set(names), {}
    for line in run([CROSS + "nm", elf]).splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[2] in wanted:
            out[parts[2]] = int(parts[0], 16)
    missing = wanted - set(out)
    if missing:
        raise ImageError(f"{elf}: no symbol {', '.join(sorted(missing))}: not a kit image")
    return out


def stack_reserved(elf: Path) -> int:
    """Bytes the linker script reserved for the stack: __StackTop - __StackLimit."""
    symbols = symbol_values(elf, "__StackTop", "__StackLimit")
    return symbols["__StackTop"] - symbols["__StackLimit"]


def heap_reserved(elf: Path) -> int:
    symbols = symbol_values(elf, "__end__", "__HeapLimit")
    return symbols["__HeapLimit"] - symbols["__end__"]


def ci_files_under(directory: Path) -> list[Path]:
    files = sorted(Path(directory).rglob("*.ci"))
    if not files:
        raise ImageError(f"no .ci files under {directory}: build with -fcallgraph-info=su")
    return files


@dataclass
class StackCheck:
    reserved: int  # bytes: __StackTop - __StackLimit
    program: Chain  # from Reset_Handler: startup, main, the policy (indirect calls not followed)
    policy: Chain  # from cdrloa_policy_step

    @property
    def fits(self) -> bool:
        return self.program.bytes <= self.reserved

    def describe(self, elf: Path) -> str:
        chain = " -> ".join(f"{name} {frame}" for name, frame in self.program.path)
        head = (
            f"{Path(elf).name}: worst call chain {self.program.bytes:,} B of stack "
            f"(cdrloa_policy_step alone: {self.policy.bytes:,} B)"
        )
        if self.fits:
            return f"{head}, {self.reserved:,} B reserved (STACK_SIZE): fits"
        return (
            f"{head} exceeds the {self.reserved:,} B reserved for the stack (STACK_SIZE); "
            f"the image would overflow it at run time. Give STACK_SIZE={self.program.bytes} or "
            f"more (make ... STACK_SIZE=N; STACK_CHECK=0 skips this check). Chain: {chain}"
        )


def check_stack(elf: Path, ci_files: list[Path]) -> StackCheck:
    policy = worst_chain(POLICY_ROOT, elf, ci_files)
    if policy.unbounded:
        raise ImageError(
            f"{elf}: the policy's call graph is unbounded at {policy.unbounded}: "
            "its stack cannot be checked"
        )
    return StackCheck(stack_reserved(elf), worst_chain(PROGRAM_ROOT, elf, ci_files), policy)


def parts_total(parts: dict, names: tuple, sections: tuple) -> int:
    return sum(parts.get((p, s), 0) for p in names for s in sections)


def report(elf: Path, ci_files: list[Path]) -> dict:
    """The figures of one kit image (the map file next to it: ELF with .map): bytes."""
    elf = Path(elf)
    map_file = elf.with_suffix(".map")
    if not map_file.is_file():
        raise ImageError(f"{map_file}: no map file next to the image (link with -Map)")
    parts, sections = map_contributions(map_file), section_sizes(elf)
    stack = check_stack(elf, ci_files)
    library = reached_library_code(POLICY_ROOT, elf)
    return {
        "image": str(elf),
        "policy_flash": parts_total(parts, ("network", "runtime"), FLASH_SECTIONS),
        "network_flash": parts_total(parts, ("network",), FLASH_SECTIONS),
        "runtime_flash": parts_total(parts, ("runtime",), FLASH_SECTIONS),
        "policy_ram": parts_total(parts, ("network", "runtime"), RAM_SECTIONS),
        "library_flash": sum(library.values()),
        "library_flash_by_part": library,
        "image_flash": sum(sections.get(s, 0) for s in FLASH_SECTIONS),
        "image_ram": sum(sections.get(s, 0) for s in RAM_SECTIONS),
        "heap_reserved": heap_reserved(elf),
        "stack_reserved": stack.reserved,
        "policy_stack": stack.policy.bytes,
        "policy_stack_chain": stack.policy.path,
        "program_stack": stack.program.bytes,
        "program_stack_chain": stack.program.path,
        "program_stack_unbounded": sorted(set(stack.program.unbounded)),
        "sections": sections,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("command", choices=("check-stack", "report"))
    parser.add_argument("elf", type=Path)
    parser.add_argument(
        "--ci", type=Path, help="directory holding the .ci files (default: the ELF's)"
    )
    args = parser.parse_args(argv)
    try:
        if not args.elf.is_file():
            raise ImageError(f"{args.elf}: no such image")
        ci = ci_files_under(args.ci or args.elf.parent)
        if args.command == "report":
            print(json.dumps(report(args.elf, ci), indent=1))
            return 0
        result = check_stack(args.elf, ci)
    except ImageError as error:
        print(f"image_footprint: {error}", file=sys.stderr)
        return 2
    print(
        f"stack check: {result.describe(args.elf)}", file=sys.stdout if result.fits else sys.stderr
    )
    return 0 if result.fits else 1


if __name__ == "__main__":
    sys.exit(main())
