"""Training runs: files, determinism, resume equivalence, configuration errors, the CLI."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from cdrloa.cli import main
from cdrloa.training.config import ConfigError, TrainConfig, load_config, resolved, to_toml
from cdrloa.training.presets import PRESETS, preset
from cdrloa.training.rundir import RunDirectoryError, check_same_run, reliable_episode
from cdrloa.training.train import train

REPO = Path(__file__).resolve().parent.parent

# the runs' environments use the session's FMU, not build/Vessel.fmu in the checkout
pytestmark = pytest.mark.usefixtures("library_fmu")

SMOKE = preset("smoke").replace(episodes=8, eval_every=2, checkpoint_every=4)


def rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_run_directory_contents(tmp_path):
    result = train(SMOKE, tmp_path / "run", progress=False)
    run = result.run_dir
    for name in ("config.toml", "metrics.csv", "evaluations.csv", "checkpoint.pt", "policy.pt"):
        assert (run / name).is_file(), name
    assert any((run / "tb").iterdir())
    metrics = rows(run / "metrics.csv")
    assert [int(r["episode"]) for r in metrics] == list(range(1, 9))
    assert {"return", "reached", "collided", "final_distance", "path_length"} <= set(metrics[0])
    assert all(int(r["steps"]) == 50 for r in metrics)
    assert [int(r["episode"]) for r in rows(run / "evaluations.csv")] == [2, 4, 6, 8]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["env_steps"] == 400
    # the resolved config spells out every setting and loads back to the same run
    reloaded = load_config(run / "config.toml")
    assert reloaded.agent["batch_size"] == 64 and reloaded.env["max_steps"] == 50
    assert reloaded.episodes == 8


@pytest.mark.slow  # three training runs (~4 s)
def test_same_seed_same_metrics_and_resume_equivalence(tmp_path):
    straight = train(SMOKE, tmp_path / "a", progress=False).run_dir
    again = train(SMOKE, tmp_path / "b", progress=False).run_dir
    assert rows(straight / "metrics.csv") == rows(again / "metrics.csv")
    # interrupted after the checkpoint at episode 4 (rows up to 5 were written), then resumed
    half = tmp_path / "c"
    train(SMOKE.replace(episodes=4), half, progress=False)
    partial = rows(straight / "metrics.csv")[:5]
    with open(half / "metrics.csv", "a", newline="") as f:
        csv.DictWriter(f, fieldnames=list(partial[0])).writerow(partial[4])
    train(SMOKE, half, resume=True, progress=False)
    assert rows(half / "metrics.csv") == rows(straight / "metrics.csv")
    assert rows(half / "evaluations.csv") == rows(straight / "evaluations.csv")
    other = train(SMOKE.replace(seed=1), tmp_path / "d", progress=False).run_dir
    assert rows(other / "metrics.csv") != rows(straight / "metrics.csv")


def test_existing_run_needs_resume(tmp_path):
    train(SMOKE.replace(episodes=2, checkpoint_every=2), tmp_path, progress=False)
    with pytest.raises(RunDirectoryError, match="already holds a run.*--resume"):
        train(SMOKE, tmp_path, progress=False)
    with pytest.raises(
        RunDirectoryError, match="checkpoint_every: 2 there, 4 here; seed: 0 there, 3 here"
    ):
        train(SMOKE.replace(seed=3), tmp_path, resume=True, progress=False)
    with pytest.raises(RunDirectoryError, match="no checkpoint.*no run was started"):
        train(SMOKE, tmp_path / "empty", resume=True, progress=False)


def test_reliable_success_definition():
    evals = [{"episode": 10 * i, "success_rate": s} for i, s in enumerate([0, 1, 0, 1, 1, 1, 1])]
    assert reliable_episode(evals, 1.0, 4) == 30
    assert reliable_episode(evals, 1.0, 5) is None


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"env": {"speed": 1}}, "unknown env keys"),
        ({"agent": {"learning_rate": 1}}, "unknown agent keys"),
        ({"agent": {"lr": -1.0}}, "agent: "),
        ({"episodes": 0}, "episodes = 0"),
        ({"guide": "oracle"}, "guide = 'oracle'"),
        ({"eval_seeds": []}, "eval_seeds"),
    ],
)
def test_config_errors_name_the_field(changes, match):
    with pytest.raises(ConfigError, match=match):
        TrainConfig(**changes)


def test_config_file_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('episodes = 5\ncolour = "red"\n')
    with pytest.raises(ConfigError, match=r"bad.toml: unknown keys \['colour'\]"):
        load_config(bad)
    bad.write_text("episodes = \n")
    with pytest.raises(ConfigError, match="cannot read config"):
        load_config(bad)
    with pytest.raises(ConfigError, match="preset = 'nope'"):
        preset("nope")


def test_cli_train_and_resume(tmp_path, capsys):
    config = tmp_path / "run.toml"
    config.write_text('name = "cli"\nepisodes = 2\neval_every = 1\ncheckpoint_every = 1\n')
    out = tmp_path / "out"
    assert main(["train", "--config", str(config), "--out", str(out), "--quiet"]) == 0
    assert "final greedy success rate" in capsys.readouterr().out
    assert main(["train", "--config", str(config), "--out", str(out), "--quiet"]) == 2
    assert "--resume" in capsys.readouterr().err
    assert main(["train", "--config", str(config), "--out", str(out), "--resume", "--quiet"]) == 0
    assert len(rows(out / "metrics.csv")) == 2
    # a shorter budget than the checkpoint holds: refused, and the run's config left as it was
    saved = (out / "config.toml").read_text()
    args = ["train", "--config", str(config), "--out", str(out), "--resume", "--quiet"]
    assert main([*args, "--episodes", "1"]) == 2
    assert "already holds 2 episodes, more than the 1 asked for" in capsys.readouterr().err
    assert (out / "config.toml").read_text() == saved


def test_cli_reports_a_diverging_run_as_an_error(tmp_path, capsys):
    config = tmp_path / "run.toml"
    config.write_text(
        'name = "diverge"\nepisodes = 3\n[agent]\nlr = 1e30\nlearning_starts = 20\n'
        "max_grad_norm = inf\n"
    )
    assert main(["train", "--config", str(config), "--out", str(tmp_path / "o"), "--quiet"]) == 1
    assert "gradient norm of the QNetwork is nan" in capsys.readouterr().err


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_matches_its_own_written_config(tmp_path, name):
    config = preset(name)
    (tmp_path / "config.toml").write_text(to_toml(resolved(config)))
    check_same_run(tmp_path, config, "test")  # no spurious difference after the TOML trip
    if config.method == "dqn":  # a longer budget is the same run; distill has no episodes
        check_same_run(tmp_path, config.replace(episodes=config.episodes + 5), "test")


def test_same_run_check_names_nested_keys_and_survives_awkward_values(tmp_path):
    config = SMOKE.replace(
        env={"reward_weights": None, "sonar_range": np.float64(3.5), "disturbance": np.bool_(1)},
        agent={**SMOKE.agent, "max_grad_norm": None},  # no clipping
    )
    written = to_toml(resolved(config))
    assert "max_grad_norm = inf" in written and "sonar_range = 3.5" in written
    assert "disturbance = true" in written
    (tmp_path / "config.toml").write_text(written)
    check_same_run(tmp_path, config, "test")
    assert load_config(tmp_path / "config.toml").dqn_config().max_grad_norm == math.inf
    nan_range = config.replace(env={**config.env, "thrust_range": [-10.0, math.nan]})
    (tmp_path / "config.toml").write_text(to_toml(resolved(nan_range)))
    check_same_run(tmp_path, nan_range, "test")  # NaN inside a list equals itself here
    (tmp_path / "config.toml").write_text(written)
    other = config.replace(agent={**config.agent, "gamma": 0.9})
    with pytest.raises(ValueError, match=r"agent\.gamma: 0\.95 there, 0\.9 here.*--config"):
        check_same_run(tmp_path, other, "test")


def test_summary_says_the_kept_policy_misses_its_targets_when_it_does(tmp_path):
    """8 episodes do not learn the paper scenario: the kept policy fails its evaluation, and
    summary.json must not claim the targets are met (it states them and the kept rates)."""
    config = SMOKE.replace(selection_seeds=[0, 1], success_threshold=1.0, selection_target=0.0)
    run = train(config, tmp_path / "run", progress=False).run_dir
    summary = json.loads((run / "summary.json").read_text())
    assert summary["targets"] == {"success_threshold": 1.0, "selection_target": 0.0}
    assert summary["selected_success_rate"] < 1.0
    assert summary["selected_meets_targets"] is False
