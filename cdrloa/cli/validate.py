"""``cdrloa validate``: the validator as a CI gate. Exit status 0 when the thresholds hold, 1
when they fail, 2 for bad input (files, options, metadata that does not fit)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..validate.runner import FAMILIES, Thresholds


def add_parsers(sub) -> None:
    p = sub.add_parser(
        "validate",
        help="fly an exported controller against the vessel FMU over many scenarios",
        description=__doc__,
    )
    controller = p.add_mutually_exclusive_group(required=True)
    controller.add_argument("--policy", type=Path, help="policy.onnx (onnxruntime in the loop)")
    controller.add_argument("--controller-fmu", type=Path, help="Controller.fmu (co-simulation)")
    controller.add_argument(
        "--run",
        type=Path,
        help="a training run (its kept torch policy), or a .pt policy file in one",
    )
    controller.add_argument(
        "--policy-dir",
        type=Path,
        help="an export folder (policy.onnx and c/, what `cdrloa export` writes): with --pil, "
        "its C runs on the emulated target",
    )
    p.add_argument(
        "--pil",
        choices=("qemu-m4",),
        help="processor in the loop: the exported C of --policy-dir on the emulated Cortex-M4F "
        "(qemu-system-arm mps2-an386, one message per control step over semihosting); the "
        "report gives the instructions per control step. Needs arm-none-eabi-gcc and QEMU: "
        "make embedded-toolchain",
    )
    p.add_argument("--fmu", type=Path, help="vessel FMU (default: the built Vessel.fmu)")
    p.add_argument(
        "--scenarios",
        default="random:200",
        help="paper | random:N[:SEED] | certified:N[:SEED] | FILE | DIR, each "
        "optionally after mirrored: (reflected port-starboard) "
        "(default random:200)",
    )
    p.add_argument("--disturbance", default="off", help="off | on | GAIN (default off)")
    p.add_argument(
        "--actuation-delay",
        type=float,
        default=0.0,
        metavar="S",
        help="seconds from a control instant until its command acts, in the nominal run "
        "(default 0; the environment's actuation_delay)",
    )
    p.add_argument(
        "--sensor-latency",
        type=float,
        default=0.0,
        metavar="S",
        help="seconds by which the pose sensors lag the vessel in the nominal run (default 0)",
    )
    p.add_argument(
        "--families", default="", help=f"comma list of families, or 'all': {','.join(FAMILIES)}"
    )
    p.add_argument(
        "--order",
        default="gauss-seidel",
        choices=("gauss-seidel", "jacobi"),
        help="co-simulation coupling (Controller FMU only)",
    )
    p.add_argument(
        "--step",
        type=float,
        metavar="H",
        help="communication step in s (Controller FMU only; must divide the control interval; "
        "default the control interval, 0.5 s). Recommended with --order jacobi: 0.1 -- Jacobi "
        "delays each hop by H (commands act H late, the pose sensors lag H), so 0.1 s keeps "
        "that lag to 0.1 s (0.5 s makes it a whole control interval) at 5x the FMU steps; "
        "smaller H gains little more",
    )
    p.add_argument("--report", type=Path, help="write report.md, summary.json, episodes.csv here")
    p.add_argument("--no-figures", action="store_true", help="report without figures")
    p.add_argument("--min-success", type=float, help="fail below this success rate (0..1)")
    p.add_argument("--max-collision", type=float, help="fail above this collision rate (0..1)")
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="validation seed: the sensor-noise and start-perturbation streams and the random "
        "family's layouts (not a training seed; --scenarios random:N:SEED has its own)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--backend",
        choices=("local", "ray"),
        help="run chunks of episodes on worker processes (local) or Ray tasks (ray; "
        "RAY_ADDRESS: a cluster); default: all in this process",
    )
    p.add_argument(
        "--workers", type=int, help="worker processes or Ray tasks at once (alone: local)"
    )
    p.set_defaults(func=run_validate)


def run_validate(args: argparse.Namespace) -> int:
    from ..validate.command import ValidationInputError, validate
    from ..validate.metrics import counted

    families = (
        FAMILIES if args.families == "all" else tuple(f for f in args.families.split(",") if f)
    )
    try:
        thresholds = Thresholds(args.min_success, args.max_collision)
    except ValueError as exc:
        raise ValidationInputError(str(exc)) from None
    outcome = validate(
        policy=args.policy,
        controller_fmu=args.controller_fmu,
        run=args.run,
        fmu=args.fmu,
        scenarios=args.scenarios,
        disturbance=args.disturbance,
        actuation_delay=args.actuation_delay,
        sensor_latency=args.sensor_latency,
        families=families,
        order=args.order,
        thresholds=thresholds,
        report=args.report,
        figures=not args.no_figures,
        seed=args.seed,
        progress=not args.quiet,
        backend=args.backend,
        workers=args.workers,
        step=args.step,
        pil=args.pil,
        policy_dir=args.policy_dir,
    )
    for r in outcome.results:
        s = r.summary
        print(
            f"{r.family:>11} | {r.label:<24} | {counted(s['episodes'], 'episode'):>14} | success "
            f"{s['success']['rate']:.3f} | collision {s['collision']['rate']:.3f} | "
            f"timeout {s['timeout']['rate']:.3f}"
        )
    print(f"coupling {outcome.info.coupling}; {outcome.info.seconds:.1f} s")
    stats = outcome.info.instructions
    if stats:
        ms = stats["estimate_ms"]
        print(
            f"target instructions per control step: min {stats['min']}, median "
            f"{stats['median']:.0f}, max {stats['max']} (estimate at "
            f"{stats['clock_hz'] / 1e6:g} MHz: {ms['median']:.2f} ms median; QEMU is not "
            "cycle-accurate)"
        )
    if outcome.report is not None:
        print(f"report: {outcome.report}")
    if not outcome.info.judged:  # nothing to fail: not a pass either (issue 27 item 14)
        print("verdict: no thresholds: not judged (--min-success / --max-collision make a gate)")
        return 0
    if outcome.passed:
        print("verdict: pass")
        return 0
    print("verdict: FAIL: " + "; ".join(outcome.info.failures))
    return 1
