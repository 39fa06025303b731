"""``cdrloa export-ssp``: one episode of the closed loop as an SSP 1.0 file (``system.ssp``) for
any SSP/FMI tool, optionally run in libcosim (the Open Simulation Platform's engine) and
compared with our own Jacobi master."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

LIBCOSIM_TOLERANCE = 1e-9  # states, libcosim vs our Jacobi master


def add_parsers(sub) -> None:
    p = sub.add_parser(
        "export-ssp", help="write the FMU closed loop as an SSP 1.0 file", description=__doc__
    )
    p.add_argument("--controller-fmu", type=Path, required=True, help="Controller.fmu (FMI 2)")
    p.add_argument("--fmu", type=Path, help="vessel FMU (default: the built Vessel.fmu)")
    p.add_argument(
        "--scenarios",
        "--scenario",
        dest="scenario",
        default="paper",
        help="the one scenario: paper | a .toml/.json scenario file (--scenario: an alias)",
    )
    p.add_argument("--disturbance", default="off", help="off | on | GAIN")
    p.add_argument(
        "--steps",
        type=int,
        help="communication steps (default: 50 control intervals' worth, 50 at --step 0.5)",
    )
    p.add_argument(
        "--step",
        type=float,
        metavar="H",
        help="communication step in s, written as the SSP's default experiment (OSP "
        "FixedStepAlgorithm baseStepSize); must divide the control interval (default the "
        "control interval, 0.5 s). Recommended: 0.1 -- a Jacobi master delays each hop by H, "
        "so 0.1 s keeps that lag short at 5x the FMU steps",
    )
    p.add_argument("--out", type=Path, default=Path("system.ssp"), help="default system.ssp")
    p.add_argument(
        "--check-libcosim",
        action="store_true",
        help="run the file in libcosimpy and compare with our Jacobi master (exit 1 if apart)",
    )
    p.set_defaults(func=run_export_ssp)


def run_export_ssp(args: argparse.Namespace) -> int:
    from ..cosim.ssp import write_ssp
    from ..fmi.builder import ensure_fmu
    from ..validate.command import (
        ValidationInputError,
        disturbance_gain,
        open_fmu_loop,
        steps_per_interval,
    )
    from ..world.sets import parse_scenarios

    scenarios = parse_scenarios(args.scenario)
    if len(scenarios) != 1:
        raise ValidationInputError(f"--scenario {args.scenario!r} must name one scenario")
    if args.steps is not None and args.steps < 1:
        raise ValidationInputError(f"--steps {args.steps} must be at least 1")
    gain = disturbance_gain(args.disturbance)
    plant = args.fmu if args.fmu is not None else ensure_fmu()
    system, metadata, close = open_fmu_loop(args.controller_fmu, plant)
    try:
        every = steps_per_interval(args.step, metadata.control_interval)
        h = metadata.control_interval / every
        steps = args.steps if args.steps is not None else 50 * every
        path = write_ssp(system, scenarios[0], args.out, disturbance_gain=gain, steps=steps, h=h)
        print(
            f"wrote {path}: Vessel + Sensors + Controller FMUs, scenario "
            f"{scenarios[0].name!r}, disturbance gain {gain:g}, {steps} steps of {h:g} s"
        )
        if not args.check_libcosim:
            return 0
        from ..cosim.ssp import run_ssp_libcosim

        ours = system.run_episode(
            scenarios[0], disturbance_gain=gain, steps=steps, h=h, order="jacobi"
        )
    finally:
        close()
    theirs = run_ssp_libcosim(path)
    gap = float(np.max(np.abs(ours.states - theirs.states)))
    same_actions = bool(np.array_equal(ours.actions, theirs.actions))
    print(
        f"libcosim vs our Jacobi master: max state difference {gap:.3g}, "
        f"same actions: {same_actions}"
    )
    return 0 if same_actions and gap <= LIBCOSIM_TOLERANCE else 1
