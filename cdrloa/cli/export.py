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
    p.add_argument(
        "--out",
        type=Path,
        required=True,
        help="output directory: it holds one export, whole or not at all (an earlier export's "
        "files that this one does not rewrite are removed; other files are left alone)",
    )
    p.add_argument(
        "--fmi",
        choices=tuple(FMI_CHOICES),
        default="both",
        help="controller FMU versions: Controller.fmu (2.0), Controller3.fmu (3.0)",
    )
    p.add_argument("--no-c", action="store_true", help="only policy.onnx (implies --fmi none)")
    p.add_argument(
        "--sanitize",
        action="store_true",
        help="instrument the controller FMUs with ASan + UBSan (Controller-asan.fmu, "
        "Controller3-asan.fmu) and add Sensors-asan.fmu / Sensors3-asan.fmu for the "
        "policy's observation, for fuzzing; load them with the ASan runtime preloaded",
    )
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(func=_export)


FMI_CHOICES = {"2": (2,), "3": (3,), "both": (2, 3), "none": ()}


def _export(args: argparse.Namespace) -> int:
    if args.sanitize and args.no_c:
        from ..export.errors import ExportError

        raise ExportError("--sanitize builds FMUs from the generated C: drop --no-c")
    return export_run(
        args.run_dir,
        args.out,
        not args.no_c,
        FMI_CHOICES[args.fmi],
        sanitize=args.sanitize,
        quiet=args.quiet,
    )


def sanitized_sensors(versions: tuple[int, ...]):
    """An ``extra`` step of the export: ``Sensors-asan.fmu`` (FMI 2) / ``Sensors3-asan.fmu``
    (FMI 3), the policy's sonar and goal geometry built with ASan + UBSan, as the validator
    builds its Sensors FMU (``cdrloa.cosim.sensors_fmu``)."""

    def build(stage: Path, metadata, sanitize: bool) -> list[Path]:
        import tempfile

        from ..cosim.sensors_fmu import CONFIG_HEADER, config_header, sensors_spec
        from ..fmi.builder import BuildOptions, build_fmu

        written = []
        with tempfile.TemporaryDirectory(prefix="cdrloa-sensors-") as tmp:
            (Path(tmp) / CONFIG_HEADER).write_text(config_header(metadata.observation_config()))
            for version in versions:
                name = "Sensors-asan.fmu" if version == 2 else f"Sensors{version}-asan.fmu"
                options = BuildOptions(fmi_version=version, sanitize=True)
                written.append(build_fmu(stage / name, options, sensors_spec(tmp)))
        return written

    return build


def export_run(
    run_dir: Path | list[Path],
    out: Path,
    c_code: bool,
    fmu_versions: tuple[int, ...],
    *,
    sanitize: bool = False,
    quiet: bool = False,
) -> int:
    """Exports a run (or several, as their ensemble) and says what was written (the export
    command and the demo)."""
    from ..export import export

    extra = sanitized_sensors(fmu_versions or (2,)) if sanitize else None
    result = export(
        run_dir,
        out,
        c_code=c_code,
        fmu_versions=fmu_versions,
        sanitize=sanitize,
        extra=extra,
    )
    if quiet:
        return 0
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
    asan = " (ASan + UBSan build)" if result.sanitize else ""
    for version, path in result.fmus.items():
        print(f"controller FMU (FMI {version}.0){asan}: {path}")
    for path in result.extra:
        print(f"sensors FMU{asan}: {path}")
    print(f"manifest (files, hashes, checks): {result.out_dir / 'export.json'}")
    return 0
