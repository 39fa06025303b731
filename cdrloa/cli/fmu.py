"""``cdrloa build-fmu``: the vessel co-simulation FMU from ``fmu_build/``."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..fmi.builder import DEFAULT_OUTPUT, BuildOptions, build_fmu
from .usage import UsageError


def add_parsers(sub) -> None:
    p = sub.add_parser("build-fmu", help="build the vessel co-simulation FMU from fmu_build/")
    p.add_argument("--fmi", type=int, choices=(2, 3), default=2, help="FMI version (default 2)")
    p.add_argument(
        "--out",
        type=Path,
        help="output path (default build/Vessel.fmu, FMI 3 build/Vessel3.fmu; with --sanitize "
        "build/Vessel-asan.fmu, build/Vessel3-asan.fmu)",
    )
    p.add_argument(
        "--sanitize",
        action="store_true",
        help="instrument with ASan + UBSan (written beside the plain build, never over it: "
        "load it with the ASan runtime preloaded)",
    )
    p.set_defaults(func=_build_fmu)


def default_output(fmi_version: int, sanitize: bool) -> Path:
    """``build/Vessel.fmu``, ``build/Vessel3.fmu``; a sanitizer build ``build/Vessel-asan.fmu``
    (``Vessel3-asan.fmu``): never the plain build's path, which ``Plant()`` and every command
    without ``--fmu`` load (an instrumented library aborts there without the ASan runtime)."""
    stem = "Vessel" if fmi_version == 2 else f"Vessel{fmi_version}"
    return DEFAULT_OUTPUT.with_name(f"{stem}{'-asan' if sanitize else ''}.fmu")


def _build_fmu(args: argparse.Namespace) -> int:
    from ..util.checks import output_file

    out = output_file(
        "--out", args.out or default_output(args.fmi, args.sanitize), error=UsageError
    )
    path = build_fmu(out, BuildOptions(fmi_version=args.fmi, sanitize=args.sanitize))
    what = "ASan + UBSan instrumented " if args.sanitize else ""
    print(f"built {what}FMI {args.fmi}.0 co-simulation FMU: {path}")
    if args.sanitize:
        print(
            "load it with the ASan runtime first: LD_PRELOAD=$(cc -print-file-name=libasan.so) "
            f"(the plain build stays at {default_output(args.fmi, False)})"
        )
    return 0
