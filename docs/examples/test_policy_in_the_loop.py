"""Closed-loop acceptance tests of an exported policy against the vessel FMU.

Copy this file into your own test suite and run it with your policy::

    cdrloa export RUN_DIR --out out --no-c   # writes out/policy.onnx
    pytest --cdrloa-policy out/policy.onnx docs/examples/

``--cdrloa-fmu PATH`` selects another vessel FMU (default: the library's own Vessel.fmu, built on
first use); ``cdrloa_policy`` / ``cdrloa_fmu`` in pytest.ini or ``[tool.pytest.ini_options]``
pin both for a project. Without a configured policy these tests are skipped, with a reason naming
the option. The fixtures and the marker come from the ``cdrloa`` pytest plugin, installed with
the package; see docs/pytest-plugin.md.

The thresholds below are requirements, not descriptions of any particular policy: the paper-mode
policy of the test suite's fixture run (``tests/data/runs/paper``) passes the paper-scenario tests
and fails the random-layout one, which is what a paper-mode policy does.
"""

import pytest

from cdrloa.testing.pytest_plugin import assert_success


# The declarative form: the marker runs the closed loop before the test body and fails the test
# (with the rates, their 95 % intervals and the worst scenarios by name) when a threshold is
# missed. The body can stay empty.
@pytest.mark.cdrloa_closed_loop("random:200", min_success=0.95, max_collision=0.0)
def test_reaches_the_goal_in_95_percent_of_200_random_scenarios_without_collision():
    """This policy reaches the goal in at least 95 % of 200 held-out random scenarios, and no
    episode collides."""


# The same kind of check written out: the cdrloa_closed_loop fixture runs any scenario set under
# any disturbance and returns the validator's outcome; assert_success judges one of its runs.
def test_paper_scenario_at_every_disturbance_gain(cdrloa_closed_loop):
    """The paper's scenario under the paper's current disturbance, and over the disturbance
    family (gains 0, 0.5, 1 and 2): the goal is reached every time without a collision."""
    outcome = cdrloa_closed_loop("paper", disturbance="on", families=["disturbance"])
    for run in range(len(outcome.results)):
        assert_success(outcome, at_least=1.0, no_collision=True, run=run)


# The marker with a body: cdrloa_outcome is the marker's outcome, for checks of your own on the
# per-episode metrics (cdrloa.validate.metrics.EpisodeMetrics) or the run summaries.
@pytest.mark.cdrloa_closed_loop("paper", disturbance="on", min_success=1.0)
def test_paper_scenario_is_quick_and_keeps_clear(cdrloa_outcome):
    """On the paper's scenario the vessel reaches the goal within 15 s and never comes closer
    than 0.4 m to an obstacle's collision boundary (example numbers: set your own)."""
    (episode,) = cdrloa_outcome.results[0].episodes
    assert episode.time_to_goal <= 15.0, f"{episode.time_to_goal:.1f} s to the goal"
    assert episode.min_clearance >= 0.4, f"min clearance {episode.min_clearance:.2f} m"
