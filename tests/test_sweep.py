"""``cdrloa sweep``: grid and random search over config keys × seeds, failed trials reported
but not fatal, a finished trial reused, and a worker killed mid-sweep (SIGKILL) costing nothing:
its trial resumes from its checkpoint and ends with exactly its episodes, once, on the local
pool and on Ray Tune alike, file for file."""

from __future__ import annotations

import csv
import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest

from cdrloa.cli import main as cli_main
from cdrloa.experiments.sweep import load_sweep, parse_sweep, run_sweep
from cdrloa.training.config import ConfigError


def test_grid_is_every_combination_times_the_seeds(tmp_path):
    rewards = ["basic", "comprehensive"]
    sweep = parse_sweep(
        {
            "base": "smoke",
            "seeds": 3,
            "episodes": 4,
            "agent": {"lr": [1e-3, 5e-4]},
            "env": {"reward": rewards},
        }
    )
    assert sweep.swept == ["agent.lr", "env.reward"] and len(sweep.configurations) == 4
    trials = sweep.make_trials(tmp_path)
    assert [t.id for t in trials[:4]] == ["c000-s0", "c000-s1", "c000-s2", "c001-s0"]
    c = trials[5].config  # configuration 1, seed 2
    assert (c.agent["lr"], c.env["reward"], c.seed, c.episodes) == (1e-3, "comprehensive", 2, 4)
    assert c.agent["learning_starts"] == 100  # the rest of the base preset stays
    assert trials[0].run_dir == tmp_path.resolve() / "trials" / "c000-s0"


def test_random_search_draws_distinct_reproducible_configurations():
    data = {
        "search": "random",
        "samples": 5,
        "seed": 3,
        "base": "smoke",
        "agent": {
            "lr": {"loguniform": [1e-4, 1e-2]},
            "n_step": {"randint": [1, 3]},
            "gamma": [0.9, 0.95],
        },
    }
    a, b = parse_sweep(data), parse_sweep(data)
    assert a.configurations == b.configurations and len(a.configurations) == 5
    assert len({json.dumps(c, sort_keys=True) for c in a.configurations}) == 5
    for c in a.configurations:
        assert 1e-4 <= c["agent.lr"] <= 1e-2 and c["agent.n_step"] in (1, 2, 3)
        assert c["agent.gamma"] in (0.9, 0.95)
    other = parse_sweep({**data, "seed": 4}).configurations
    assert other != a.configurations


@pytest.mark.parametrize(
    "data, match",
    [
        ({"search": "grid", "agent": {"lr": {"uniform": [0.1, 0.2]}}}, "distributions need"),
        ({"eval_seeds": [0, 1]}, r"list setting: give its candidates as a list of lists"),
        ({"agent": {"lr": []}}, "at least one candidate"),
        ({"agent": {"nonsense": [1, 2]}}, r"unknown agent keys \['nonsense'\]"),
        ({"seeds": 0}, "at least 1"),
        ({"search": "random", "samples": 5, "agent": {"lr": [1e-3, 5e-4]}}, "only 2 distinct"),
        ({"search": "bayes"}, "must be one of"),
        ({"base": "nonexistent"}, "is not one of"),
        ({"validation": {"scenarios": "random:abc"}}, r"\[validation\]"),
    ],
)
def test_bad_sweep_files_are_refused_naming_the_key(data, match):
    with pytest.raises(ConfigError, match=match):
        parse_sweep(data)


def test_a_list_setting_is_swept_with_a_list_of_lists():
    sweep = parse_sweep({"base": "smoke", "eval_seeds": [[0], [0, 1]]})
    assert [c["eval_seeds"] for c in sweep.configurations] == [[0], [0, 1]]


@pytest.mark.slow
def test_failed_trials_are_reported_not_fatal_and_finished_ones_reused(tmp_path, capsys):
    spec = tmp_path / "val.toml"
    spec.write_text(
        'base = "smoke"\nseeds = 1\nepisodes = 2\n'
        'env.reward = ["basic", "nonsense", "comprehensive"]\n'
        '[validation]\nscenarios = "random:4:1"\n'
    )
    out = tmp_path / "out"
    args = ["sweep", str(spec), "--out", str(out), "--workers", "2", "--quiet"]
    assert cli_main(args) == 1  # after the others finished
    err = capsys.readouterr().err
    assert "trial c001-s0 failed: ConfigError: [env] settings: reward = 'nonsense'" in err
    rows = list(csv.DictReader((out / "trials.csv").open()))
    assert [(r["trial"], r["status"]) for r in rows] == [
        ("c000-s0", "ok"),
        ("c001-s0", "failed"),
        ("c002-s0", "ok"),
    ]
    assert all(r["validation_success"] != "" for r in rows if r["status"] == "ok")
    ranked = list(csv.DictReader((out / "summary.csv").open()))
    assert ranked[-1]["configuration"] == "c001" and ranked[-1]["failed"] == "1"
    assert "validation_success" in ranked[0]
    summary = (out / "summary.md").read_text()
    assert "ranked by mean closed-loop validation success" in summary
    assert "## Failed trials (1 of 3)" in summary and (out / "errors" / "c001-s0.txt").exists()
    assert (out / "summary.png").stat().st_size > 1000
    metrics = out / "trials" / "c000-s0" / "metrics.csv"
    stamp = metrics.stat().st_mtime_ns
    outcome = run_sweep(load_sweep(spec), out, workers=2, progress=False)
    assert len(outcome.failed) == 1 and metrics.stat().st_mtime_ns == stamp  # reused as it was


KILL_SWEEP = """
name = "kill"
base = "smoke"
seeds = 1
episodes = 30
agent.lr = [1e-3, 5e-4]
"""


def _episodes(path: Path) -> list[int]:
    return [int(r["episode"]) for r in csv.DictReader(path.open())]


class Killer(threading.Thread):
    """SIGKILLs the trainer of the first trial found mid-run (a checkpoint written, rows
    still to come): its pid is the one its run directory's lock file names."""

    def __init__(self, out: Path):
        super().__init__(daemon=True)
        self.out, self.killed, self.stop = out, None, threading.Event()

    def run(self) -> None:
        while not self.stop.is_set() and self.killed is None:
            for run in sorted((self.out / "trials").glob("c*")):
                lock, metrics = run / ".lock", run / "metrics.csv"
                try:
                    holder = lock.read_text().split()  # "pid role" (lock_run_dir)
                    pid, rows = holder[0] if holder else "", len(metrics.read_text().splitlines())
                except OSError:
                    continue
                if pid.isdigit() and int(pid) != os.getpid() and 8 <= rows < 25:
                    os.kill(int(pid), signal.SIGKILL)
                    self.killed = (run.name, int(pid))
                    return
            time.sleep(0.02)


def _killed_sweep(tmp_path: Path, backend: str) -> tuple[Path, str]:
    spec = tmp_path / "kill.toml"
    spec.write_text(KILL_SWEEP)
    out = tmp_path / backend
    killer = Killer(out)
    killer.start()
    try:
        outcome = run_sweep(load_sweep(spec), out, backend=backend, workers=2, progress=False)
    finally:
        killer.stop.set()
        killer.join()
    assert killer.killed is not None, "the trials ended before a worker could be killed"
    assert not outcome.failed
    for run in (out / "trials").iterdir():
        assert _episodes(run / "metrics.csv") == list(range(1, 31)), run  # each once, none lost
        assert _episodes(run / "evaluations.csv") == list(range(2, 31, 2)), run
    killed_run = out / "trials" / killer.killed[0]
    assert len(list((killed_run / "tb").glob("events.out.tfevents.*"))) == 2  # resumed once
    rows = list(csv.DictReader((out / "trials.csv").open()))
    assert sorted(r["trial"] for r in rows) == ["c000-s0", "c001-s0"]
    return out, killer.killed[0]


@pytest.fixture(scope="module")
def local_killed(tmp_path_factory):
    return _killed_sweep(tmp_path_factory.mktemp("sweep"), "local")


@pytest.mark.slow
def test_a_worker_killed_mid_sweep_resumes_its_trial_on_the_local_pool(local_killed):
    out, _ = local_killed
    assert (out / "summary.md").exists()


@pytest.mark.slow
def test_a_worker_killed_mid_sweep_resumes_its_trial_on_ray_tune(
    ray_started, local_killed, tmp_path
):
    out, _ = _killed_sweep(tmp_path, "ray")
    assert list((out / "tune").glob("grid-*/c000-s0"))  # the Tune experiment in the out dir
    local_out, _ = local_killed
    for run in ("c000-s0", "c001-s0"):  # the same work gives the same files on either backend
        for name in ("metrics.csv", "evaluations.csv", "config.toml"):
            a = (out / "trials" / run / name).read_bytes()
            assert a == (local_out / "trials" / run / name).read_bytes(), (run, name)
