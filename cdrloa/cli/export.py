"""``cdrloa export``: a trained run (or several, as their Q-mean ensemble) as ``policy.onnx``,
generated C and controller FMUs."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parsers(sub) -> None:
    p = sub.add_parser(
        "export", help="export a trained run: policy.onnx, generated C, Controller.fmu"
    )
    p.add_argument(
        "run_dir",
        type=Path,
        nargs="+",
        help="a finished run (config.toml + policy.pt), or a .pt policy file in one "
        "(e.g. RUN/last_policy.pt); several: their Q-mean ensemble",
    )
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument(
        "--fmi",
        choices=tuple(FMI_CHOICES),
        default="both",
        help="controller FMU versions: Controller.fmu (2.0), Controller3.fmu (3.0)",
    )
    p.add_argument("--no-c", action="store_true", help="only policy.onnx (implies --fmi none)")
    p.set_defaults(func=_export)


FMI_CHOICES = {"2": (2,), "3": (3,), "both": (2, 3), "none": ()}


def _export(args: argparse.Namespace) -> int:
    return export_run(args.run_dir, args.out, not args.no_c, FMI_CHOICES[args.fmi])


def export_run(
    run_dir: Path | list[Path], out: Path, c_code: bool, fmu_versions: tuple[int, ...]
) -> int:
    """Exports a run (or several, as their ensemble) and says what was written (the export
    command and the demo)."""
    from ..export import export

    result = export(run_dir, out, c_code=c_code, fmu_versions=fmu_versions)
    if len(result.members) > 1:
        print(f"{result.metadata.run_name}: one network, the mean of the members' Q-values")
    print(
        f"policy.onnx: {result.onnx_path} (torch vs onnxruntime: max relative difference "
        f"{result.self_check_max_rel:.2g})"
    )
    if result.c is not None:
        print(
            f"C: {result.c.directory} (network {result.c.network_symbol}; emx-onnx-cgen verify "
            f"OK, max ULP {result.c.verify_max_ulp})"
        )
    if result.kit is not None:
        kit = result.kit
        if kit["measured"]:
            ins = kit["instructions"]
            print(
                f"Cortex-M4F (kit image): policy flash {kit['policy_flash']} B, worst stack "
                f"{kit['policy_stack']} B, {ins['median']:g} instructions per step (median)"
            )
        else:
            print(f"Cortex-M4F figures {kit['reason']}")
    for version, path in result.fmus.items():
        print(f"controller FMU (FMI {version}.0): {path}")
    print(f"manifest (files, hashes, checks): {result.out_dir / 'export.json'}")
    return 0
