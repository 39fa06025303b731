"""The reproduction pipeline end to end on a tiny budget: runs, figures, table, claims."""

from __future__ import annotations

import csv
import json

import pytest

from cdrloa.experiments.reproduce import (
    LEARNER_SEED_STRIDE,
    experiments,
    kept_run,
    learner_runs,
    report,
    reproduce,
    run_all,
)
from cdrloa.training.config import ConfigError
from cdrloa.training.rundir import RunDirectoryError
from cdrloa.util.stats import iqm


def test_iqm():
    assert iqm([1, 2, 3, 4]) == 2.5
    assert iqm([10, 1, 100, 2, 3, 4, 5, 6]) == 4.5


def test_tiny_reproduction(tmp_path):
    exps = [e for e in experiments(calm_episodes=10) if not e.disturbance]
    seeds = [0, 1]
    run_all(tmp_path, exps, seeds, workers=2)
    summaries = report(tmp_path, exps, seeds)
    assert set(summaries) == {"basic", "end_enhancement", "comprehensive"}
    text = (tmp_path / "results.md").read_text()
    assert "| basic |" in text and "Overshoot with the basic reward" in text
    with open(tmp_path / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["experiment"] for r in rows] == ["basic", "end_enhancement", "comprehensive"]
    # one evaluation cannot make 4 consecutive successes: censored at budget + 1
    assert all(float(r["reliable_success_median"]) == 11.0 for r in rows)
    # no kept policy is robust after 10 episodes: every run trains on to twice its budget and
    # each seed tries all 3 learners; the learning-speed columns above read learner 0's first
    # 10 episodes
    assert all(r["trained_per_seed"] == "[60, 60]" for r in rows)
    assert all(r["learners_per_seed"] == "[3, 3]" for r in rows)
    runs = tmp_path / "runs" / "basic"
    assert sorted(p.name for p in runs.iterdir()) == [
        "seed0",
        "seed0-restart1",
        "seed0-restart2",
        "seed1",
        "seed1-restart1",
        "seed1-restart2",
    ]
    restart = json.loads((runs / "seed1-restart2" / "summary.json").read_text())
    assert restart["seed"] == 1 + 2 * LEARNER_SEED_STRIDE
    assert "episodes trained per seed" in text and "verified on 80 more" in text
    assert "a fresh learner" in text
    figures = {p.name for p in (tmp_path / "figures").iterdir()}
    assert {"trajectory_basic.png", "controls_basic.png", "learning_curves.png"} <= figures
    assert all((tmp_path / "figures" / f).stat().st_size > 1000 for f in figures)


def test_every_run_keeps_a_verified_policy_and_trains_on_until_it_has_one():
    for exp in experiments(unguided=False) + experiments(unguided=True):
        config = exp.config(0)
        assert (config.verification_starts, config.selection_target) == (80, 0.95)
        assert config.extra_episodes == config.episodes == exp.episodes
        assert len(config.selection_seeds) == 20 and config.selection_start_noise == [0.3, 0.2]


def _finished_run(run, meets: bool, rate: float | None) -> None:
    run.mkdir(parents=True)
    summary = {"episodes": 300, "selected_meets_targets": meets}
    (run / "summary.json").write_text(json.dumps(summary | {"selected_robust_success_rate": rate}))


@pytest.mark.parametrize(
    "learners, kept, tried",
    [
        ([(True, 0.96)], 0, 1),
        ([(False, 0.79), (True, 0.95), (False, 0.99)], 1, 2),  # a stale third is not counted
        ([(False, 0.79), (False, 0.92), (False, None)], 1, 3),  # none met: the best verified
        ([(False, None), (False, None)], 0, 2),  # none verified: the first
    ],
)
def test_a_seed_delivers_its_first_learner_that_met_the_targets(tmp_path, learners, kept, tried):
    exp = experiments()[0]
    for k, (meets, rate) in enumerate(learners):
        _finished_run(exp.run_dir(tmp_path, 3, k), meets, rate)
    runs = learner_runs(tmp_path, exp, 3)
    assert len(runs) == tried and kept_run(runs)[0] == exp.run_dir(tmp_path, 3, kept)
    assert [r for r, _ in learner_runs(tmp_path, exp, 3, learners=1)] == [exp.run_dir(tmp_path, 3)]


def test_learners_must_be_a_positive_integer(tmp_path):
    with pytest.raises(ConfigError, match="learners = 0 must be an integer >= 1"):
        run_all(tmp_path, experiments()[:1], [0], learners=0)


def test_an_unguided_reproduction_explores_without_the_guide(tmp_path):
    from cdrloa.training.presets import preset

    guided, unguided = experiments(), experiments(unguided=True)
    assert [e.name for e in unguided] == [e.name for e in guided]
    for exp in unguided:
        config = exp.config(3)
        assert config.guide == "none" and config.agent["guide_fraction"] == 0.0
        assert config.agent["explore_repeat"] == "zeta" and config.agent["novelty_bonus"] == 10.0
        assert config.start_noise == preset("paper").start_noise and config.env == exp.env
    for name, disturbed, episodes in (
        ("paper-unguided", False, 300),
        ("paper-disturbed-unguided", True, 1000),
    ):
        config = preset(name)
        assert config.guide == "none" and config.episodes == episodes
        assert bool(config.env.get("disturbance")) is disturbed
        assert config.agent["novelty_features"] == [4, 5]  # the observed x, y
    exps = [
        e
        for e in experiments(calm_episodes=10, unguided=True)
        if e.reward == "basic" and not e.disturbance
    ]
    run_all(tmp_path, exps, [0], workers=1)
    report(tmp_path, exps, [0])
    assert "Exploration: unguided" in (tmp_path / "results.md").read_text()


def test_finished_runs_with_a_larger_budget_are_refused(tmp_path):
    exps = [e for e in experiments(calm_episodes=2) if e.reward == "basic" and not e.disturbance]
    run_all(tmp_path, exps, [0], workers=1)
    longer = [e for e in experiments(calm_episodes=3) if e.reward == "basic" and not e.disturbance]
    run_all(tmp_path, longer, [0], workers=1)  # continues the 2-episode run to 3
    summary = json.loads((tmp_path / "runs" / "basic" / "seed0" / "summary.json").read_text())
    assert summary["episodes"] == 3
    with pytest.raises(ValueError, match="more than the 2 asked for"):
        run_all(tmp_path, exps, [0], workers=1)


def test_runs_made_with_other_settings_are_refused_before_any_training(tmp_path):
    exps = [e for e in experiments(calm_episodes=2) if e.reward == "basic" and not e.disturbance]
    run_all(tmp_path, exps, [0, 1], workers=1)
    runs = tmp_path / "runs" / "basic"
    saved = runs / "seed1" / "config.toml"
    text = saved.read_text()
    assert "gamma = 0.95\n" in text
    saved.write_text(text.replace("gamma = 0.95\n", "gamma = 0.9\n"))  # an older default, say
    longer = [e for e in experiments(calm_episodes=3) if e.reward == "basic" and not e.disturbance]
    with pytest.raises(
        ValueError, match=r"other settings \(agent\.gamma: 0\.9 there, 0\.95 here.*delete"
    ):
        run_all(tmp_path, longer, [0, 1], workers=1)
    # seed 0 comes first and would have been continued to 3 episodes had the check run late
    assert json.loads((runs / "seed0" / "summary.json").read_text())["episodes"] == 2


def test_a_fresh_clone_without_checkpoints_or_policies_retrains_to_the_same_result(tmp_path):
    exps = [e for e in experiments(calm_episodes=2) if e.reward == "basic" and not e.disturbance]
    run_all(tmp_path, exps, [0], workers=1)
    run = tmp_path / "runs" / "basic" / "seed0"
    metrics = (run / "metrics.csv").read_text()
    (run / "checkpoint.pt").unlink()  # what git does not carry
    (run / "policy.pt").unlink()
    run_all(tmp_path, exps, [0], workers=1)
    assert (run / "policy.pt").exists() and (run / "metrics.csv").read_text() == metrics
    report(tmp_path, exps, [0])  # reads the policy: works again


@pytest.mark.parametrize(
    "damage, match",
    [
        (b"", r"line 1: expected the header .* found 'an empty file'"),
        (None, "is missing"),
        (b"header only", "line 1: expected the header"),
        ("keep header", r"holds no rows for episode 10\b"),
        ("bad value", r"line 2: a damaged row"),
    ],
)
def test_report_refuses_a_damaged_evaluation_history_naming_the_file(tmp_path, damage, match):
    exps = [e for e in experiments(calm_episodes=10) if e.reward == "basic" and not e.disturbance]
    run_all(tmp_path, exps, [0], workers=1)
    path = tmp_path / "runs" / "basic" / "seed0" / "evaluations.csv"
    lines = path.read_bytes().splitlines(keepends=True)
    # the header, the evaluation at episode 10 and one at 20 (trained on: none was verified)
    assert len(lines) == 3
    if damage is None:
        path.unlink()
    elif damage == "keep header":
        path.write_bytes(lines[0])
    elif damage == "bad value":
        path.write_bytes(lines[0] + lines[1].replace(b",", b",x", 1))
    else:
        path.write_bytes(damage)
    with pytest.raises(RunDirectoryError, match=match) as info:
        report(tmp_path, exps, [0])
    assert str(path) in str(info.value)
    assert not (tmp_path / "results.md").exists() and not (tmp_path / "figures").exists()


def test_a_corrupt_summary_stops_the_reproduction_naming_it(tmp_path):
    exps = [e for e in experiments(calm_episodes=2) if e.reward == "basic" and not e.disturbance]
    run_all(tmp_path, exps, [0], workers=1)
    summary = tmp_path / "runs" / "basic" / "seed0" / "summary.json"
    summary.write_text('{"episodes": 2,')
    with pytest.raises(RunDirectoryError, match=r"summary\.json: not a readable run summary"):
        run_all(tmp_path, exps, [0], workers=1)


def test_reproduce_needs_a_seed(tmp_path):
    with pytest.raises(ConfigError, match="at least one seed"):
        reproduce(tmp_path, [], calm_episodes=2, disturbed_episodes=2)
    assert not (tmp_path / "runs").exists()
