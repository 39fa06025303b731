"""The ``cdrloa`` command line: one entry point, one subcommand per job, one module per command
group (``fmu``: build-fmu, ``demo``, ``train``, ``experiments``: reproduce and sweep, ``export``,
``validate``, ``ssp``: export-ssp). argparse lives here only."""

from __future__ import annotations

import argparse
import re
import sys

from ..fmi.builder import BuildError
from ..util.shadowing import check_not_shadowed
from . import demo, experiments, export, fmu, ssp, train, validate

check_not_shadowed()  # before anything else can fail on an empty cdrloa


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__

    parser = argparse.ArgumentParser(
        prog="cdrloa",
        description="Concise deep RL obstacle avoidance for underactuated marine vessels.",
    )
    parser.add_argument("--version", action="version", version=f"cdrloa {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    for group in (fmu, demo, train, experiments, export, validate, ssp):
        group.add_parsers(sub)
    for command in sub.choices.values():
        _plain_text(command)
    return parser


_LITERAL = re.compile(r"``([^`]+)``|`([^`]+)`")


def _plain(text: str | None) -> str | None:
    """Help text without reStructuredText/Markdown literals (``x``, `x`): the terminal shows
    them as they are, backticks and all."""
    if not text:
        return text
    return _LITERAL.sub(lambda m: m.group(1) or m.group(2), text)


def _plain_text(parser: argparse.ArgumentParser) -> None:
    """Every help string, description and epilog of one subcommand, made plain."""
    parser.description = _plain(parser.description)
    parser.epilog = _plain(parser.epilog)
    for action in parser._actions:
        if isinstance(action.help, str):
            action.help = _plain(action.help)


# Errors that mean the user's input is unusable: exit status 2, as argparse uses. Each is named
# by the module that defines it (tests/test_cli.py checks), see _bad_input_errors.
BAD_INPUT_ERRORS = (
    ("cdrloa.cli.usage", "UsageError"),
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
