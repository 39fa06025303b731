"""The pytest plugin (``cdrloa.testing.pytest_plugin``): generated test suites run by ``pytester``
against a real exported policy and a real vessel FMU.

Most runs are in-process (``runpytest_inprocess``); the one that checks what the plugin costs a
plain run (no header line, nothing heavy imported) is a subprocess, so its ``sys.modules`` is
its own.
"""

from __future__ import annotations

import os
import shutil
from importlib.metadata import entry_points
from pathlib import Path

# pytester drops every module first imported inside an in-process run once the run ends; the
# runs below import the validator, onnxruntime and fmpy, so import them here, once.
import fmpy  # noqa: F401
import onnxruntime  # noqa: F401
import pytest

import cdrloa.validate.command as command
from cdrloa.export import export
from cdrloa.testing.pytest_plugin import ClosedLoop, assert_success, format_outcome

pytest_plugins = ["pytester"]

REPO = Path(__file__).resolve().parent.parent
PAPER_RUN = REPO / "tests" / "data" / "runs" / "paper"  # tests/data/make_fixtures.py
EXAMPLE = REPO / "docs" / "examples" / "test_policy_in_the_loop.py"
ENTRY_POINT = any(
    ep.value == "cdrloa.testing.pytest_plugin" for ep in entry_points(group="pytest11")
)
AUTOLOAD = ENTRY_POINT and not os.environ.get("PYTEST_DISABLE_PLUGIN_AUTOLOAD")
# -p with the module name on top of the autoloaded entry point would register it twice
PLUGIN = () if AUTOLOAD else ("-p", "cdrloa.testing.pytest_plugin")
NO_POLICY = "no cdrloa policy configured: pass --cdrloa-policy PATH*"


@pytest.fixture(scope="module")
def policy(tmp_path_factory) -> Path:
    """The paper-mode policy: reaches the goal on the paper scenario, fails most random ones."""
    out = tmp_path_factory.mktemp("plugin-policy")
    return export(PAPER_RUN, out, c_code=False, fmu_versions=()).onnx_path


@pytest.fixture
def run(pytester):
    def run(*args):
        return pytester.runpytest_inprocess(*PLUGIN, "-p", "no:cacheprovider", *args)

    return run


@pytest.fixture
def configured(run, policy, vessel_fmu):
    """A run with --cdrloa-policy and --cdrloa-fmu given."""
    return lambda *args: run(f"--cdrloa-policy={policy}", f"--cdrloa-fmu={vessel_fmu}", *args)


PAPER_TESTS = """
import pytest
from cdrloa.testing.pytest_plugin import assert_success

def test_fixture(cdrloa_closed_loop, cdrloa_policy, cdrloa_fmu):
    assert cdrloa_closed_loop.policy == cdrloa_policy and cdrloa_closed_loop.fmu == cdrloa_fmu
    outcome = cdrloa_closed_loop("paper")
    assert outcome.results[0].summary["success"]["rate"] == 1.0
    assert_success(outcome, at_least=1.0, no_collision=True)

@pytest.mark.cdrloa_closed_loop("paper", min_success=1.0, max_collision=0.0)
def test_marker():
    pass

@pytest.mark.cdrloa_closed_loop(scenarios="paper", disturbance="on", min_success=1.0)
def test_marker_outcome(cdrloa_outcome):
    assert cdrloa_outcome.passed
    assert cdrloa_outcome.info.scenarios == "paper"
    assert cdrloa_outcome.results[0].conditions.disturbance_gain == 1.0
"""

RANDOM_TESTS = """
import pytest
from cdrloa.testing.pytest_plugin import assert_success

def test_fixture(cdrloa_closed_loop):
    assert_success(cdrloa_closed_loop("random:20"), at_least=0.99)

@pytest.mark.cdrloa_closed_loop("random:20", min_success=0.99)
def test_marker():
    pass
"""


def test_paper_scenario_passes_and_the_header_names_the_files(
    configured, pytester, policy, vessel_fmu
):
    pytester.makepyfile(PAPER_TESTS)
    result = configured()
    result.assert_outcomes(passed=3)
    result.stdout.fnmatch_lines(
        [f"cdrloa: policy {policy} (--cdrloa-policy); vessel FMU {vessel_fmu} (--cdrloa-fmu)"]
    )


def test_random_scenarios_fail_with_rates_intervals_and_worst_scenarios(configured, pytester):
    pytester.makepyfile(RANDOM_TESTS)
    result = configured()
    result.assert_outcomes(failed=2)
    message = [
        "*closed-loop check failed: success rate 0.* (*/20) is below the required 0.99",
        "*onnx policy */policy.onnx against */Vessel.fmu (gauss-seidel)",
        "*run: nominal (scenarios random:20; disturbance gain 0), 20 episodes",
        "*  success   0.* (*/20), 95 % CI [[]0.*, 0.*[]]",
        "*  collision *, 95 % CI [[]*[]]",
        "*  timeout   *, 95 % CI [[]*[]]",
        "*worst scenarios (5 of * unsuccessful):",
        "*  random-2026-*  collision  min clearance -*",
    ]
    result.stdout.fnmatch_lines(["*_ test_fixture _*", "*def test_fixture*", *message])
    result.stdout.fnmatch_lines(["*_ test_marker _*", *message])
    # the marker's failure is the message alone, not a traceback into the plugin
    assert "pytest_plugin.py" not in result.stdout.str()


def test_no_policy_skips_with_the_option_named(run, pytester):
    pytester.makepyfile(PAPER_TESTS)
    result = run("-rs")
    result.assert_outcomes(skipped=3)
    result.stdout.fnmatch_lines([f"SKIPPED [[]1[]] *: {NO_POLICY}"] * 3)
    assert "cdrloa:" not in result.stdout.str()  # nothing configured: no header line


def test_ini_paths_resolve_against_the_rootdir(run, pytester, monkeypatch, policy, vessel_fmu):
    (pytester.path / "policies").mkdir()
    shutil.copy(policy, pytester.path / "policies" / "policy.onnx")
    pytester.makeini(f"[pytest]\ncdrloa_policy = policies/policy.onnx\ncdrloa_fmu = {vessel_fmu}\n")
    sub = pytester.mkdir("sub")
    (sub / "test_paper.py").write_text(PAPER_TESTS)
    monkeypatch.chdir(sub)
    result = run()
    result.assert_outcomes(passed=3)
    result.stdout.fnmatch_lines(
        [
            f"cdrloa: policy {pytester.path / 'policies' / 'policy.onnx'} (ini cdrloa_policy); "
            f"vessel FMU {vessel_fmu} (ini cdrloa_fmu)"
        ]
    )
    result = run(f"--cdrloa-policy={policy}")  # the command line wins
    result.assert_outcomes(passed=3)
    result.stdout.fnmatch_lines([f"cdrloa: policy {policy} (--cdrloa-policy); *(ini cdrloa_fmu)"])


def test_a_missing_ini_policy_fails_the_tests_that_use_it(run, pytester):
    pytester.makeini("[pytest]\ncdrloa_policy = out/policy.onnx\n")
    pytester.makepyfile("def test_plain():\n    pass\n" + PAPER_TESTS)
    result = run()
    result.assert_outcomes(passed=1, errors=3)
    missing = pytester.path / "out" / "policy.onnx"
    result.stdout.fnmatch_lines([f"ini cdrloa_policy {missing}: no such policy file"] * 3)


@pytest.mark.parametrize(
    ("option", "name", "problem"),
    [
        ("--cdrloa-policy", "missing.onnx", "no such policy file"),
        ("--cdrloa-fmu", "missing.fmu", "no such vessel FMU file"),
        ("--cdrloa-policy", "policy.txt", "not a policy: expected a .onnx or a Controller .fmu"),
        ("--cdrloa-policy", "out", "is a directory; give the policy.onnx or Controller.fmu in it"),
    ],
)
def test_bad_command_line_paths_are_usage_errors(run, pytester, option, name, problem):
    (pytester.path / "policy.txt").write_text("not a policy")
    (pytester.path / "out").mkdir()
    pytester.makepyfile("def test_plain():\n    pass\n")
    result = run(option, name)
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stderr.fnmatch_lines([f"ERROR: {option} {pytester.path / name}: {problem}"])


def test_marker_misuse_is_reported_on_the_test(run, pytester):
    pytester.makepyfile(
        """
        import pytest

        @pytest.mark.cdrloa_closed_loop(scenario="paper")
        def test_typo():
            pass

        @pytest.mark.cdrloa_closed_loop("paper", min_success=95)
        def test_percent():
            pass

        def test_outcome_without_marker(cdrloa_outcome):
            pass
        """
    )
    result = run("--strict-markers")
    result.assert_outcomes(errors=3)
    result.stdout.fnmatch_lines_random(
        [
            "*@pytest.mark.cdrloa_closed_loop: unknown arguments [[]'scenario'[]]; known: "
            "scenarios, *",
            "*@pytest.mark.cdrloa_closed_loop: min_success=95 must be in [[]0, 1[]]",
            "*the cdrloa_outcome fixture needs a @pytest.mark.cdrloa_closed_loop(...) on the test*",
        ]
    )


def test_a_bad_scenario_spec_names_itself(configured, pytester):
    pytester.makepyfile(
        """
        def test_spec(cdrloa_closed_loop):
            cdrloa_closed_loop("random:lots")
        """
    )
    result = configured()
    result.assert_outcomes(failed=1)
    result.stdout.fnmatch_lines(["*cdrloa closed loop (onnx *policy.onnx): *'random:lots'*"])


def test_a_conftest_fixture_can_supply_the_policy(run, pytester, policy, vessel_fmu):
    pytester.makeconftest(
        f"""
        import pytest
        from pathlib import Path

        @pytest.fixture(scope="session")
        def cdrloa_policy():
            return Path({str(policy)!r})

        @pytest.fixture(scope="session")
        def cdrloa_fmu():
            return Path({str(vessel_fmu)!r})
        """
    )
    pytester.makepyfile(PAPER_TESTS)
    run().assert_outcomes(passed=3)


def test_the_documented_example(configured, pytester):
    """docs/examples: the paper-mode policy passes the paper-scenario checks and fails the
    random-layout requirement."""
    shutil.copy(EXAMPLE, pytester.path / EXAMPLE.name)
    result = configured("-rA")
    result.assert_outcomes(passed=2, failed=1)
    result.stdout.fnmatch_lines_random(
        [
            "PASSED *::test_paper_scenario_at_every_disturbance_gain",
            "PASSED *::test_paper_scenario_is_quick_and_keeps_clear",
            "FAILED *::test_reaches_the_goal_in_95_percent_of_200_random_scenarios_"
            "without_collision*",
            "closed-loop check failed: success rate * (*/200) is below the required 0.95; "
            "collision rate * (*/200), none allowed",
        ]
    )


def test_help_lists_the_options(run):
    run("--help").stdout.fnmatch_lines_random(
        [
            "*--cdrloa-policy=PATH*",
            "*--cdrloa-fmu=PATH*",
            "*cdrloa_policy (string):*",
            "*cdrloa_fmu (string):*",
        ]
    )


def test_a_plain_run_is_untouched(pytester, monkeypatch):
    """Installed, the plugin loads in every run: it adds no header line and imports none of the
    validator, fmpy or onnxruntime."""
    assert ENTRY_POINT, "no pytest11 entry point: reinstall with pip install --no-deps -e ."
    monkeypatch.delenv("PYTEST_DISABLE_PLUGIN_AUTOLOAD", raising=False)
    pytester.makepyfile(
        """
        import sys

        def test_plain(request):
            assert request.config.pluginmanager.has_plugin("cdrloa")  # the entry point
            heavy = ("onnxruntime", "fmpy", "cdrloa.validate", "cdrloa.validate.command")
            assert [name for name in heavy if name in sys.modules] == []
        """
    )
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider")
    result.assert_outcomes(passed=1)
    result.stdout.fnmatch_lines(["plugins: *cdrloa-*"])  # pytest's own list of plugins
    assert not [line for line in result.outlines if line.startswith("cdrloa")]  # no header


# ---------------------------------------------------------------------------------------------
# the helpers, on real outcomes


@pytest.fixture(scope="module")
def outcomes(policy, vessel_fmu):
    loop = ClosedLoop(policy, vessel_fmu)
    return {
        "paper": loop("paper", disturbance="on", families=["disturbance"]),
        "random": loop("random:20"),
    }


def test_assert_success_judges_the_chosen_run(outcomes):
    paper, random = outcomes["paper"], outcomes["random"]
    assert_success(paper, at_least=1.0, no_collision=True)
    assert_success(paper, run="gain 2")
    assert_success(random, at_least=0.0)
    with pytest.raises(AssertionError, match=r"collision rate 0\.\d+ \(\d+/20\), none allowed"):
        assert_success(random, at_least=None, no_collision=True)
    with pytest.raises(AssertionError, match=r"collision rate .* at most 0\.1 allowed"):
        assert_success(random, at_least=None, max_collision=0.1)
    with pytest.raises(ValueError, match="no such family or label"):
        assert_success(paper, run="noise")
    with pytest.raises(ValueError, match=r"at_least|min_success"):
        assert_success(paper, at_least=95)
    assert "every episode reached the goal" in format_outcome(paper, run="disturbance")
    assert "worst scenarios (3 of" in format_outcome(random, worst=3)


def test_closed_loop_caches_runs_and_rejudges_thresholds(outcomes, monkeypatch, policy):
    calls = []

    def fake_validate(**kwargs):
        calls.append(kwargs)
        return outcomes["random"]

    monkeypatch.setattr(command, "validate", fake_validate)
    loop = ClosedLoop(policy, Path("Vessel.fmu"))
    strict = loop("random:20", min_success=0.99)
    lenient = loop("random:20", min_success=0.0)
    assert len(calls) == 1 and not strict.passed and lenient.passed
    assert strict.info.failures and not lenient.info.failures
    loop("random:20", cache=False)
    loop("random:20", report="out")  # writes a report: never cached
    assert len(calls) == 3
    with pytest.raises(TypeError, match="bound to"):
        loop("paper", fmu="other.fmu")


def test_a_controller_fmu_is_flown_by_co_simulation(outcomes, monkeypatch):
    """Told apart by the suffix: a .fmu goes to validate(controller_fmu=...)."""
    calls = []
    monkeypatch.setattr(command, "validate", lambda **kw: calls.append(kw) or outcomes["paper"])
    loop = ClosedLoop(Path("out/Controller.fmu"), Path("Vessel.fmu"))
    assert loop.kind == "controller-fmu"
    loop("paper", order="jacobi")
    (kwargs,) = calls
    assert kwargs["controller_fmu"] == Path("out/Controller.fmu") and "policy" not in kwargs
    assert kwargs["order"] == "jacobi"
