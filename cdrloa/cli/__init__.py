"""The ``cdrloa`` command line: one entry point, one subcommand per job, one module per command
group (``fmu``: build-fmu, ``demo``, ``train``, ``experiments``: reproduce and sweep, ``export``,
``validate``, ``ssp``: export-ssp). argparse lives here only."""

from __future__ import annotations

import argparse
import sys

from ..fmi.builder import BuildError
from . import demo, experiments, export, fmu, ssp, train, validate


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cdrloa",
        description="Concise deep RL obstacle avoidance for underactuated marine vessels.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for group in (fmu, demo, train, experiments, export, validate, ssp):
        group.add_parsers(sub)
    return parser


# Errors that mean the user's input is unusable: exit status 2, as argparse uses. Each is named
# by the module that defines it (tests/test_cli.py checks), see _bad_input_errors.
BAD_INPUT_ERRORS = (
    ("cdrloa.export.errors", "ExportError"),
    ("cdrloa.fmi.errors", "FMUFileError"),
    ("cdrloa.policy.onnx_policy", "PolicyFileError"),
    ("cdrloa.policy.onnx_policy", "PolicyInputError"),
    ("cdrloa.policy.metadata", "PolicyMetadataError"),
    ("cdrloa.world.scenario", "ScenarioError"),
    ("cdrloa.validate.command", "ValidationInputError"),
    ("cdrloa.validate.report", "ReportFolderError"),
    ("cdrloa.cosim.master", "CosimError"),
    ("cdrloa.cosim.ssp", "SSPError"),
    ("cdrloa.training.config", "ConfigError"),
    ("cdrloa.agent.dqn", "CheckpointError"),
    ("cdrloa.training.rundir", "RunDirectoryError"),
    ("cdrloa.backend.base", "BackendError"),
)


def _bad_input_errors() -> tuple[type[Exception], ...]:
    """The classes of BAD_INPUT_ERRORS whose modules are imported: an exception can only come
    from a module that ran, and importing the others (torch among them) would take seconds on
    the way out of a light command such as a failing ``cdrloa build-fmu``."""
    return tuple(
        getattr(sys.modules[module], name)
        for module, name in BAD_INPUT_ERRORS
        if module in sys.modules
    )


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "no_c", False):
        args.fmi = "none"
    try:
        return args.func(args)
    except _bad_input_errors() as exc:
        print(f"cdrloa {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except (BuildError, OSError, ValueError, RuntimeError, ArithmeticError) as exc:
        print(f"cdrloa {args.command}: error: {exc}", file=sys.stderr)
        return 1
