"""What the commands print, in words (issue 27 items 14, 15): no "episode None", no median
that is really "never", help without literal backticks, presets described, ``--version``."""

from __future__ import annotations

import subprocess
import sys
from types import SimpleNamespace

import pytest

from cdrloa.cli import build_parser, main
from cdrloa.cli.experiments import reliable_text
from cdrloa.cli.train import outcome_text


def test_train_says_never_not_episode_none():
    result = SimpleNamespace(
        first_success_episode=None, reliable_success_episode=None, final_success_rate=0.0
    )
    text = outcome_text(result, 20)
    assert "None" not in text
    assert "no greedy success within 20 episodes" in text
    assert "not reliable within 20 episodes" in text
    reached = SimpleNamespace(
        first_success_episode=4, reliable_success_episode=12, final_success_rate=1.0
    )
    assert outcome_text(reached, 20).startswith("first success at episode 4, reliable success at")


def test_sweep_says_never_within_the_budget_not_budget_plus_one():
    never = {
        "reliable_success_median": 21.0,
        "budget": 20,
        "reliable_per_seed": [None, None, 7],
        "finished": 3,
    }
    text = reliable_text(never)
    assert "21" not in text and "never within 20 episodes (2 of 3 seeds never)" in text
    some = {**never, "reliable_success_median": 7.0, "reliable_per_seed": [7, 7, None]}
    assert reliable_text(some) == "reliable success median 7 episodes; 1 of 3 seeds never"


def test_sweep_summary_cell_says_never():
    from cdrloa.experiments.sweep.report import _summary_cell

    row = {"reliable_success_median": 21.0, "reliable_success_iqm": 21.0, "budget": 20}
    assert _summary_cell(row, "reliable_success_median", "{:.0f}") == "never (> 20)"
    assert (
        _summary_cell({**row, "reliable_success_median": 3.0}, "reliable_success_median", "{:.0f}")
        == "3"
    )


def _helps(parser):
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    for name, command in sub.choices.items():
        yield name, command.format_help()


def test_help_has_no_literal_backticks():
    for name, text in _helps(build_parser()):
        assert "`" not in text, (name, [line for line in text.splitlines() if "`" in line])


def test_reproduce_options_all_have_help():
    sub = next(a for a in build_parser()._actions if a.__class__.__name__ == "_SubParsersAction")
    for action in sub.choices["reproduce"]._actions:
        assert action.help, action.option_strings
    for option in ("--out", "--calm-episodes", "--quiet"):
        assert option in sub.choices["reproduce"].format_help()


def test_train_help_lists_every_preset_with_a_description():
    from cdrloa.training.presets import PRESETS

    text = dict(_helps(build_parser()))["train"]
    for name in PRESETS:
        line = next((ln for ln in text.splitlines() if ln.split()[:1] == [name]), None)
        assert line is not None and len(line.split()) > 2, name


@pytest.mark.parametrize("command", ["export", "reproduce", "train", "validate", "sweep"])
def test_quiet_exists_on_the_long_running_commands(command):
    assert "--quiet" in dict(_helps(build_parser()))[command]


def test_version(capsys):
    from cdrloa import __version__

    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.strip() == f"cdrloa {__version__}"
    run = subprocess.run(
        [sys.executable, "-m", "cdrloa.cli", "--version"], capture_output=True, text=True
    )
    assert run.returncode == 0 and run.stdout.strip() == f"cdrloa {__version__}"


def test_build_fmu_sanitize_never_writes_the_plain_build(monkeypatch, capsys):
    # issue 27 item 12: build/Vessel.fmu is what Plant() and every command without --fmu load
    import cdrloa.cli.fmu as fmu_cli
    from cdrloa.fmi.builder import DEFAULT_OUTPUT

    built = []
    monkeypatch.setattr(fmu_cli, "build_fmu", lambda out, options: built.append((out, options)))
    assert main(["build-fmu", "--sanitize"]) == 0
    assert main(["build-fmu", "--sanitize", "--fmi", "3"]) == 0
    assert main(["build-fmu"]) == 0
    assert [(out.name, o.sanitize) for out, o in built] == [
        ("Vessel-asan.fmu", True),
        ("Vessel3-asan.fmu", True),
        ("Vessel.fmu", False),
    ]
    assert all(out.parent == DEFAULT_OUTPUT.parent for out, _ in built)
    assert "LD_PRELOAD" in capsys.readouterr().out


def test_export_ssp_takes_scenarios_as_validate_does_and_the_old_spelling_still():
    parser = build_parser()
    base = ["export-ssp", "--controller-fmu", "C.fmu"]
    new = parser.parse_args([*base, "--scenarios", "s.toml"])
    old = parser.parse_args([*base, "--scenario", "s.toml"])
    assert new.scenario == old.scenario == "s.toml"
