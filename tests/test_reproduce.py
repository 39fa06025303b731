"""The reproduction pipeline end to end on a tiny budget: runs, figures, table, claims."""

from __future__ import annotations

import csv

from cdrloa.reproduce import experiments, iqm, report, run_all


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
    figures = {p.name for p in (tmp_path / "figures").iterdir()}
    assert {"trajectory_basic.png", "controls_basic.png", "learning_curves.png"} <= figures
    assert all((tmp_path / "figures" / f).stat().st_size > 1000 for f in figures)
