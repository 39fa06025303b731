"""Two sweeps on one --out (issue 27 item 4): the second is refused at once (exit 2, one line
naming the first's pid), touches no trial, and the first's summary counts every seed it
finished. Real processes."""

from __future__ import annotations

import csv
import time

import pytest
from cli_process import cli

pytestmark = pytest.mark.slow


SWEEP = """
name = "lock"
base = "smoke"
seeds = 2
episodes = 12
agent.lr = [1e-3]
"""


def test_a_second_sweep_on_one_out_is_refused_naming_the_first(tmp_path):
    spec = tmp_path / "lock.toml"
    spec.write_text(SWEEP)
    out = tmp_path / "out"
    first = cli("sweep", str(spec), "--out", str(out), "--workers", "1", "--quiet")
    lock, deadline = out / ".lock", time.monotonic() + 120
    while not (lock.exists() and lock.read_text().split() == [str(first.pid), "sweep"]):
        assert first.poll() is None, first.communicate()
        assert time.monotonic() < deadline, "the first sweep never locked its --out"
        time.sleep(0.01)
    second = cli("sweep", str(spec), "--out", str(out), "--workers", "1", "--quiet")
    _, err = second.communicate(timeout=300)
    assert first.poll() is None, "the first sweep ended too soon for this test"
    assert second.returncode == 2, err
    assert err.count("\n") == 1 and err.startswith("cdrloa sweep: error: ")
    assert f"in use by another sweep (pid {first.pid})" in err and "--out" in err
    _, err = first.communicate(timeout=600)
    assert first.returncode == 0, err
    rows = list(csv.DictReader((out / "trials.csv").open()))
    assert [(r["trial"], r["status"]) for r in rows] == [("c000-s0", "ok"), ("c000-s1", "ok")]
    ranked = list(csv.DictReader((out / "summary.csv").open()))
    assert [(r["finished"], r["failed"]) for r in ranked] == [("2", "0")]
    assert "Failed trials" not in (out / "summary.md").read_text()
