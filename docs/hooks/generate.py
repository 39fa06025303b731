"""mkdocs hook: pages generated at build time, so the reference cannot drift from the code.

- reference/cli.md from the argparse parser (``cdrloa.cli.build_parser``);
- reference/config.md from the dataclasses and tables the run configuration reads, each key
  with its default and the comment beside it in the source (units live there);
- pages that have their home elsewhere in the repository (BENCHMARKS.md, CHANGELOG.md, the
  embedded kit's export/README.md, research/README.md), included as they are.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import os
import re
from pathlib import Path

from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[2]
INCLUDED = {
    "results/benchmarks.md": "BENCHMARKS.md",
    "changelog.md": "CHANGELOG.md",
    "guides/embedded-kit.md": "export/README.md",
    "results/research.md": "research/README.md",
}


def on_files(files, config):
    for uri, source in INCLUDED.items():
        text = (ROOT / source).read_text(encoding="utf-8")
        files.append(File.generated(config, uri, content=_unlink(text, source)))
    files.append(File.generated(config, "reference/cli.md", content=cli_reference()))
    files.append(File.generated(config, "reference/config.md", content=config_reference()))
    return files


def _unlink(text: str, source: str) -> str:
    """Relative links of an included file point into the repository, not the site: keep their
    text, name the repository path."""
    base = Path(source).parent

    def plain(match: re.Match) -> str:
        label, target = match.group(1), match.group(2)
        if re.match(r"[a-z]+://", target) or target.startswith("#"):
            return match.group(0)
        return f"{label} (`{(base / target).as_posix()}`)"

    return re.sub(r"(?<!!)\[([^\]]+)\]\(([^)]+)\)", plain, text)


# --- CLI ------------------------------------------------------------------------------------


def cli_reference() -> str:
    from cdrloa.cli import build_parser

    os.environ["COLUMNS"] = "100"  # argparse wraps to the terminal: the page must not depend on it
    parser = build_parser()
    out = [
        "# Command line",
        "",
        "Generated from the argparse parser at build time. Every command exits 0 on success, "
        "1 when a check it runs fails and 2 for bad input ([exit status](errors.md)).",
        "",
        "```text",
        parser.format_help().rstrip(),
        "```",
    ]
    for action in parser._actions:  # argparse keeps subparsers only here
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                out += ["", f"## cdrloa {name}", "", "```text", sub.format_help().rstrip(), "```"]
    return "\n".join(out) + "\n"


# --- configuration --------------------------------------------------------------------------


def _comments(source: str) -> dict[str, str]:
    """Each key of a dataclass body or dict literal -> the comments before and beside it."""
    notes: dict[str, str] = {}
    pending: list[str] = []
    for line in source.splitlines():
        stripped = line.strip()
        if stripped.startswith("#"):
            pending.append(stripped.lstrip("# "))
            continue
        key = re.match(r'\s*"?([a-z_][a-z0-9_]*)"?\s*[:=]', line)
        if key and (line.startswith("    ") and not line.startswith("        ")):
            beside = line.split("  # ", 1)[1] if "  # " in line else ""
            notes[key.group(1)] = " ".join([*pending, beside]).strip()
        if not stripped or key or stripped.startswith(("def ", "@", "class ")):
            pending = []
    return notes


def _value(value) -> str:
    if dataclasses.is_dataclass(value) or callable(value):
        return ""
    if isinstance(value, tuple):
        value = list(value)
    text = repr(value).replace("None", "none").replace("True", "true").replace("False", "false")
    return f"`{text}`"


def _table(rows) -> list[str]:
    out = ["| key | default | meaning |", "|---|---|---|"]
    for key, default, note in rows:
        out.append(f"| `{key}` | {default} | {note.replace('|', '/')} |")
    return out


def _dataclass_rows(cls, skip=()):
    notes = _comments(inspect.getsource(cls))
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = "required"
        yield f.name, _value(default), notes.get(f.name, "")


def config_reference() -> str:
    from cdrloa.agent.config import DQNConfig
    from cdrloa.training import config as run_config
    from cdrloa.training.student_config import DistillSettings, FinetuneSettings

    env_notes = _comments(inspect.getsource(run_config).split("ENV_DEFAULTS", 1)[1].split("\n}")[0])
    sections = [
        (
            "Top level",
            "`cdrloa train --config FILE` reads a TOML file; every key is optional. "
            "`config.toml` in a run directory holds every key resolved.",
            list(
                _dataclass_rows(
                    run_config.TrainConfig, skip=("env", "agent", "distill", "finetune")
                )
            ),
        ),
        (
            "[env]",
            "The environment's keyword arguments (`gym.make('cdrloa/VesselAvoid-v0', ...)`).",
            [(k, _value(v), env_notes.get(k, "")) for k, v in run_config.ENV_DEFAULTS.items()],
        ),
        (
            "[agent]",
            "The DQN's settings (`cdrloa.agent.DQNConfig`).",
            list(_dataclass_rows(DQNConfig)),
        ),
        (
            "[distill]",
            'With `method = "distill"`: DAgger from a privileged teacher.',
            list(_dataclass_rows(DistillSettings)),
        ),
        (
            "[finetune]",
            'With `method = "distill"`: PPO fine-tuning anchored to the distilled student.',
            list(_dataclass_rows(FinetuneSettings)),
        ),
    ]
    out = [
        "# Configuration keys",
        "",
        "Generated from the dataclasses at build time: defaults as the code has them, the "
        "comment beside each key in the source as its meaning (units in brackets or after "
        "the number). Presets (`cdrloa train --preset NAME`) are these keys filled in; "
        "`cdrloa train --help` lists them.",
    ]
    for title, intro, rows in sections:
        out += ["", f"## {title}", "", intro, "", *_table(rows)]
    return "\n".join(out) + "\n"
