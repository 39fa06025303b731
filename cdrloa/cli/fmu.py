"""``cdrloa build-fmu``: the vessel co-simulation FMU from ``fmu_build/``."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..fmi.builder import DEFAULT_OUTPUT, BuildOptions, build_fmu


def add_parsers(sub) -> None:
    p = sub.add_parser("build-fmu", help="build the vessel co-simulation FMU from fmu_build/")
    p.add_argument("--fmi", type=int, choices=(2, 3), default=2, help="FMI version (default 2)")
    p.add_argument("--out", type=Path, help="output path (default build/Vessel.fmu)")
    p.add_argument("--sanitize", action="store_true", help="instrument with ASan + UBSan")
    p.set_defaults(func=_build_fmu)


def _build_fmu(args: argparse.Namespace) -> int:
    out = args.out or (DEFAULT_OUTPUT if args.fmi == 2 else DEFAULT_OUTPUT.with_name("Vessel3.fmu"))
    path = build_fmu(out, BuildOptions(fmi_version=args.fmi, sanitize=args.sanitize))
    print(f"built FMI {args.fmi}.0 co-simulation FMU: {path}")
    return 0
