"""Run directories keep their data: resume refuses a history that does not cover its checkpoint,
one trainer at a time holds a directory, the checkpoint carries its own settings, writes are
atomic and crash-safe (no litter, the umask respected), damaged files are refused by name, and a
trainer SIGKILLed at many moments and resumed ends with the files of an uninterrupted run.

Crash moments inside file writes come from ``CDRLOA_TEST_KILL_IN_WRITE`` (see
cdrloa/util/atomic.py): the process SIGKILLs itself inside the n-th atomic write of a file, after
the new content is in the temp file and before the replace."""

from __future__ import annotations

import csv
import json
import os
import random
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest
import torch
from cli_process import cli

from cdrloa.agent.dqn import DQN, CheckpointError
from cdrloa.cli import main
from cdrloa.fmi.builder import default_fmu_path
from cdrloa.training.presets import preset
from cdrloa.training.rundir import RunDirectoryError, RunLockedError, lock_run_dir
from cdrloa.training.train import train, train_or_reuse
from cdrloa.util.atomic import atomic_open, remove_stale_temp_files, write_text_atomic

SMOKE = preset("smoke").replace(episodes=6, eval_every=2, checkpoint_every=2)
REPO = Path(__file__).resolve().parent.parent


def rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def episodes(path) -> list[int]:
    return [int(r["episode"]) for r in rows(path)]


def keep_lines(path: Path, n: int) -> None:
    """Keep the header and the first n rows of a CSV file."""
    lines = path.read_bytes().splitlines(keepends=True)
    path.write_bytes(b"".join(lines[: n + 1]))


def dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def config_file(tmp_path: Path, episodes: int, checkpoint_every: int = 1) -> Path:
    path = tmp_path / f"run{episodes}.toml"
    path.write_text(
        f'name = "crash"\nepisodes = {episodes}\neval_every = 2\n'
        f"checkpoint_every = {checkpoint_every}\n[agent]\nlearning_starts = 100\n"
    )
    return path


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """A finished 6-episode smoke run (checkpoint at episode 6), to copy from."""
    out = tmp_path_factory.mktemp("finished") / "run"
    train(SMOKE, out, progress=False)
    return out


def copy_run(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(".lock"))
    return dst


# --- resume checks the history against the checkpoint -------------------------------------------


def test_resume_refuses_metrics_that_stop_before_the_checkpoint(finished, tmp_path):
    run = copy_run(finished, tmp_path / "run")
    keep_lines(run / "metrics.csv", 2)
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    with pytest.raises(RunDirectoryError) as info:
        train(SMOKE.replace(episodes=8), run, resume=True, progress=False)
    message = str(info.value)
    assert str(run / "metrics.csv") in message and "episodes 3–6" in message
    assert str(run / "checkpoint.pt") in message
    after = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file() and p.name != ".lock"}
    assert after == before  # refused before anything was rewritten


def test_resume_refuses_evaluations_with_a_gap(finished, tmp_path):
    run = copy_run(finished, tmp_path / "run")
    lines = (run / "evaluations.csv").read_bytes().splitlines(keepends=True)
    (run / "evaluations.csv").write_bytes(b"".join(lines[:2] + lines[3:]))  # drop episode 4
    with pytest.raises(RunDirectoryError, match=r"evaluations\.csv.*episode 4\b"):
        train(SMOKE.replace(episodes=8), run, resume=True, progress=False)
    (run / "evaluations.csv").unlink()
    with pytest.raises(RunDirectoryError, match=r"evaluations\.csv.*missing"):
        train(SMOKE.replace(episodes=8), run, resume=True, progress=False)


def test_resume_refuses_a_damaged_row_inside_the_history(finished, tmp_path):
    run = copy_run(finished, tmp_path / "run")
    lines = (run / "metrics.csv").read_bytes().splitlines(keepends=True)
    lines[3] = b"3,-12.5\r\n"
    (run / "metrics.csv").write_bytes(b"".join(lines))
    with pytest.raises(RunDirectoryError, match=r"metrics\.csv.*line 4"):
        train(SMOKE.replace(episodes=8), run, resume=True, progress=False)


def test_resume_drops_rows_after_the_checkpoint_and_a_torn_last_line(finished, tmp_path):
    straight = train(SMOKE.replace(episodes=8), tmp_path / "straight", progress=False).run_dir
    run = copy_run(finished, tmp_path / "run")
    extra = (straight / "metrics.csv").read_bytes().splitlines(keepends=True)[7]  # episode 7
    with open(run / "metrics.csv", "ab") as f:
        f.write(extra + b"8,-3")  # a row the checkpoint does not cover, then a torn one
    train(SMOKE.replace(episodes=8), run, resume=True, progress=False)
    for name in ("metrics.csv", "evaluations.csv"):
        assert (run / name).read_bytes() == (straight / name).read_bytes(), name


def test_cli_exit_2_for_a_history_that_does_not_cover_the_checkpoint(finished, tmp_path, capsys):
    run = copy_run(finished, tmp_path / "run")
    keep_lines(run / "metrics.csv", 0)
    config = tmp_path / "smoke.toml"
    config.write_text((run / "config.toml").read_text().replace("episodes = 6", "episodes = 8"))
    args = ["train", "--config", str(config), "--out", str(run), "--resume", "--quiet"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("cdrloa train: error: ") and "episodes 1–6" in err


def test_a_resume_rewrite_that_dies_midway_leaves_the_history_intact(tmp_path):
    """The process may die inside the rewrite at resume -- here the file-size limit is hit, as
    on a full disk; a kill is the crash test's job. metrics.csv must still be the old file, not
    a truncated one. 400 two-step episodes make metrics.csv larger than any file written before
    the rewrite (the FMU's extracted binary is the largest), so the limit falls inside it."""
    text = (
        'name = "long"\nepisodes = 400\neval_every = 1000\ncheckpoint_every = 400\n'
        "[agent]\nlearning_starts = 100\n[env]\nmax_steps = 2\n"
    )
    (tmp_path / "a.toml").write_text(text)
    (tmp_path / "b.toml").write_text(text.replace("episodes = 400", "episodes = 401"))
    run = tmp_path / "run"
    first = cli("train", "--config", str(tmp_path / "a.toml"), "--out", str(run), "--quiet")
    assert first.wait(120) == 0, first.stderr.read()
    metrics = (run / "metrics.csv").read_bytes()
    with zipfile.ZipFile(default_fmu_path()) as fmu:
        biggest_other = max(
            [i.file_size for i in fmu.infolist()] + [(run / "config.toml").stat().st_size]
        )
    limit = (biggest_other + len(metrics)) // 2
    assert biggest_other < limit < len(metrics)
    code = (
        "import resource, sys\n"
        f"resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit}))\n"
        "from cdrloa.cli import main\n"
        "sys.exit(main(sys.argv[1:]))\n"
    )
    args = ["train", "--config", str(tmp_path / "b.toml"), "--out", str(run), "--resume"]
    limited = subprocess.run(
        [sys.executable, "-c", code, *args, "--quiet"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert limited.returncode == 1 and "File too large" in limited.stderr, limited.stderr
    assert (run / "metrics.csv").read_bytes() == metrics
    assert not [p.name for p in run.iterdir() if p.name.endswith(".tmp")]
    again = cli(*args, "--quiet")
    assert again.wait(120) == 0, again.stderr.read()
    assert episodes(run / "metrics.csv") == list(range(1, 402))


# --- one trainer per run directory ----------------------------------------------------------------


def test_two_trainers_on_one_out_one_is_refused_naming_the_other(tmp_path, capsys):
    config = config_file(tmp_path, 20, checkpoint_every=20)  # no checkpoint until the end
    out = tmp_path / "run"
    first = cli("train", "--config", str(config), "--out", str(out), "--quiet")
    deadline = time.monotonic() + 60
    while _last_episode(out / "metrics.csv") < 1:  # training, so it holds the directory
        assert first.poll() is None and time.monotonic() < deadline, first.stderr.read()
        time.sleep(0.01)
    assert main(["train", "--config", str(config), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert first.poll() is None, "the first trainer ended too soon for this test"
    assert err.startswith("cdrloa train: error: ")
    assert f"in use by another trainer (pid {first.pid})" in err
    assert first.wait(120) == 0, first.stderr.read()
    assert episodes(out / "metrics.csv") == list(range(1, 21))
    assert episodes(out / "evaluations.csv") == list(range(2, 21, 2))


def test_the_lock_names_its_holder_and_is_released(tmp_path):
    holder = rf"in use by another trainer \(pid {os.getpid()}\)"
    with lock_run_dir(tmp_path):
        with pytest.raises(RunLockedError, match=holder):
            train(SMOKE, tmp_path, progress=False)
    with lock_run_dir(tmp_path):  # released on exit
        pass
    assert not (tmp_path / "metrics.csv").exists()


def test_the_lock_of_a_killed_trainer_is_free(tmp_path):
    code = (
        "import sys, time\nfrom cdrloa.training.rundir import lock_run_dir\n"
        f"with lock_run_dir({str(tmp_path)!r}):\n    print('locked', flush=True)\n"
        "    time.sleep(60)\n"
    )
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "locked"
    with pytest.raises(RunLockedError, match=rf"pid {holder.pid}\)"):
        with lock_run_dir(tmp_path):
            pass
    holder.kill()
    holder.wait()
    with lock_run_dir(tmp_path):
        pass


@pytest.mark.parametrize("link", ["symbolic", "hard"])
def test_a_lock_file_planted_as_a_link_is_refused_and_its_target_left_alone(tmp_path, link):
    """``ln -s victim RUN/.lock`` (or a hard link): the trainer must not open the victim and
    truncate it to write its pid; it refuses, naming the lock file, exit 2."""
    victim = tmp_path / "victim"
    victim.write_text("precious\n")
    run = tmp_path / "run"
    run.mkdir()
    (os.symlink if link == "symbolic" else os.link)(victim, run / ".lock")
    config = config_file(tmp_path, 2)
    proc = cli("train", "--config", str(config), "--out", str(run), "--resume", "--quiet")
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2, err
    assert victim.read_text() == "precious\n"
    assert err.count("\n") == 1 and err.startswith("cdrloa train: error: ")
    assert str(run / ".lock") in err
    assert ("symbolic link" if link == "symbolic" else "2 hard links") in err
    with pytest.raises(RunDirectoryError, match="never followed" if link == "symbolic" else "hard"):
        with lock_run_dir(run):
            pass


def test_a_trainer_killed_before_its_first_checkpoint_resumes_to_the_same_files(tmp_path):
    """SIGKILLed after a few episodes but before the first checkpoint (which comes at the end):
    ``--resume`` has nothing to continue, so it starts the run again from episode 0, says so,
    and ends with the files of an uninterrupted run."""
    config = config_file(tmp_path, 8, checkpoint_every=8)
    reference = cli("train", "--config", str(config), "--out", str(tmp_path / "ref"), "--quiet")
    run = tmp_path / "run"
    proc = cli("train", "--config", str(config), "--out", str(run), "--quiet")
    deadline = time.monotonic() + 120
    while _last_episode(run / "metrics.csv") < 3:
        assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()
        time.sleep(0.01)
    proc.kill()
    assert proc.wait(60) == -signal.SIGKILL
    assert not (run / "checkpoint.pt").exists() and (run / "config.toml").exists()
    resumed = cli("train", "--config", str(config), "--out", str(run), "--resume", "--quiet")
    _, err = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, err
    assert "no checkpoint yet" in err and "starting it again from episode 0" in err
    assert reference.wait(300) == 0, reference.stderr.read()
    ref = tmp_path / "ref"
    for name in ("metrics.csv", "evaluations.csv"):
        assert (run / name).read_bytes() == (ref / name).read_bytes(), name
    mine, theirs = (torch.load(d / "policy.pt", weights_only=True) for d in (run, ref))
    for key, tensor in mine["q_net"].items():
        assert torch.equal(tensor, theirs["q_net"][key]), key


def test_resume_where_no_run_was_started_is_refused_saying_so(tmp_path, capsys):
    config = config_file(tmp_path, 2)
    args = ["train", "--config", str(config), "--out", str(tmp_path / "none"), "--quiet"]
    assert main([*args, "--resume"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no run was started" in err and "drop --resume" in err


# --- the checkpoint carries its settings -------------------------------------------------------


def test_resume_without_config_toml_compares_with_the_checkpoint(finished, tmp_path):
    run = copy_run(finished, tmp_path / "run")
    (run / "config.toml").unlink()
    other = SMOKE.replace(episodes=8, env={"reward": "end_enhancement"})
    with pytest.raises(ValueError, match=r"checkpoint\.pt.*env\.reward: 'basic' there") as info:
        train(other, run, resume=True, progress=False)
    assert "'end_enhancement' here" in str(info.value)
    assert not (run / "config.toml").exists()  # not rewritten to claim the other reward
    train(SMOKE.replace(episodes=8), run, resume=True, progress=False)  # its own settings: fine
    assert "episodes = 8" in (run / "config.toml").read_text()


def test_a_checkpoint_without_settings_is_not_resumed(finished, tmp_path):
    run = copy_run(finished, tmp_path / "run")
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    assert "basic" in state.pop("run_config")
    torch.save(state, run / "checkpoint.pt")
    with pytest.raises(ValueError, match=r"config\.toml was written by a run with other settings"):
        train(SMOKE.replace(episodes=8, seed=3), run, resume=True, progress=False)
    with pytest.raises(RunDirectoryError, match=r"checkpoint\.pt does not record the settings"):
        train(SMOKE.replace(episodes=8), run, resume=True, progress=False)  # config.toml or not
    (run / "config.toml").unlink()
    with pytest.raises(RunDirectoryError, match=r"checkpoint\.pt does not record the settings"):
        train(SMOKE.replace(episodes=8), run, resume=True, progress=False)


# --- atomic writes ------------------------------------------------------------------------------


def test_temp_files_carry_the_writer_pid_and_only_dead_writers_litter_is_removed(tmp_path):
    with atomic_open(tmp_path / "checkpoint.pt", "wb") as f:
        f.write(b"x")
        (temp,) = tmp_path.glob(".checkpoint.pt.*.tmp")
        assert f".checkpoint.pt.{os.getpid()}." in temp.name
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]
    dead = tmp_path / f".checkpoint.pt.{dead_pid()}.abcd1234.tmp"
    alive = tmp_path / f".policy.pt.{os.getpid()}.abcd1234.tmp"
    unrelated = tmp_path / ".notes.tmp"
    for p in (dead, alive, unrelated):
        p.write_bytes(b"partial")
    assert remove_stale_temp_files(tmp_path) == [dead]
    assert not dead.exists() and alive.exists() and unrelated.exists()


def test_a_new_start_removes_the_litter_of_a_killed_writer(finished, tmp_path):
    run = copy_run(finished, tmp_path / "run")
    litter = run / f".checkpoint.pt.{dead_pid()}.k1ll3d00.tmp"
    litter.write_bytes(b"half a checkpoint")
    train(SMOKE.replace(episodes=7), run, resume=True, progress=False)
    assert not litter.exists()


@pytest.mark.parametrize("umask", [0o022, 0o027, 0o002, 0o077])
def test_atomic_files_get_the_mode_the_umask_allows(tmp_path, umask):
    old = os.umask(umask)
    try:
        path = write_text_atomic(tmp_path / "a.txt", "text\n")
        with atomic_open(tmp_path / "b.bin", "wb") as f:
            f.write(b"\0")
    finally:
        os.umask(old)
    for p in (path, tmp_path / "b.bin"):
        assert p.stat().st_mode & 0o777 == 0o666 & ~umask, oct(p.stat().st_mode)


def test_a_failed_atomic_write_keeps_the_old_file_and_leaves_no_temp(tmp_path):
    path = write_text_atomic(tmp_path / "summary.json", "old\n")
    with pytest.raises(RuntimeError):
        with atomic_open(path) as f:
            f.write("new, half")
            raise RuntimeError("died")
    assert path.read_text() == "old\n" and [p.name for p in tmp_path.iterdir()] == [path.name]


# --- damaged files are refused by name -----------------------------------------------------------


def damaged_files(finished: Path, tmp_path: Path) -> dict[str, Path]:
    good = (finished / "checkpoint.pt").read_bytes()
    out = {}
    for name, data in {
        "empty": b"",
        "random": random.Random(0).randbytes(4096),
        "truncated": good[: len(good) // 2],
        "text": b"not a checkpoint\n",
    }.items():
        out[name] = tmp_path / f"{name}.pt"
        out[name].write_bytes(data)
    state = torch.load(finished / "checkpoint.pt", weights_only=True)
    for key in ("q_net", "counters", "replay"):
        out[f"no-{key}"] = tmp_path / f"no-{key}.pt"
        torch.save({k: v for k, v in state.items() if k != key}, out[f"no-{key}"])
    out["wrong-shape"] = tmp_path / "wrong-shape.pt"
    bad = dict(state, q_net={k: v[..., :1] for k, v in state["q_net"].items()})
    torch.save(bad, out["wrong-shape"])
    out["a-list"] = tmp_path / "a-list.pt"
    torch.save([1, 2, 3], out["a-list"])
    return out


def test_damaged_checkpoints_and_policies_are_refused_naming_the_path(finished, tmp_path):
    for name, path in damaged_files(finished, tmp_path).items():
        policy_intact = name in ("no-counters", "no-replay")
        loaders = [DQN.load_checkpoint] + ([] if policy_intact else [DQN.load])
        for load in loaders:
            with pytest.raises(CheckpointError) as info:
                load(path)
            assert str(path) in str(info.value), (name, str(info.value))
            assert len(str(info.value)) < 800, (name, str(info.value))


def test_cli_resume_from_a_damaged_checkpoint_exits_2(finished, tmp_path, capsys):
    run = copy_run(finished, tmp_path / "run")
    data = (run / "checkpoint.pt").read_bytes()
    (run / "checkpoint.pt").write_bytes(data[: len(data) // 3])
    config = tmp_path / "c.toml"
    config.write_text((run / "config.toml").read_text())
    assert main(["train", "--config", str(config), "--out", str(run), "--resume", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("cdrloa train: error: ") and str(run / "checkpoint.pt") in err


@pytest.mark.parametrize("text", ["", "{", "[]", '{"episodes": "six"}', '{"name": "x"}'])
def test_a_corrupt_summary_is_refused_naming_it(finished, tmp_path, text):
    run = copy_run(finished, tmp_path / "run")
    (run / "summary.json").write_text(text)
    with pytest.raises(RunDirectoryError, match=r"summary\.json"):
        train_or_reuse(SMOKE, run)


# --- a trainer killed at many moments ends where an uninterrupted one does ---------------------


def _last_episode(path: Path) -> int:
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        return 0
    complete = [line for line in lines[1:] if line.count(",") >= 5]
    return int(complete[-1].split(",")[0]) if complete else 0


def _run_until_killed(config: Path, run: Path, plan: tuple) -> int:
    """One trainer process (resuming if there is a checkpoint), killed as ``plan`` says."""
    args = ["train", "--config", str(config), "--out", str(run), "--quiet"]
    args += ["--resume"] if (run / "checkpoint.pt").exists() else []
    kind, *what = plan
    env = {"CDRLOA_TEST_KILL_IN_WRITE": what[0]} if kind == "write" else {}
    started = _last_episode(run / "metrics.csv")
    proc = cli(*args, env=env)
    deadline = time.monotonic() + 60
    if kind == "time":
        try:
            proc.wait(what[0])
        except subprocess.TimeoutExpired:
            proc.kill()
    elif kind == "rows":
        more, delay = what
        while proc.poll() is None and _last_episode(run / "metrics.csv") < started + more:
            assert time.monotonic() < deadline
            time.sleep(0.005)
        time.sleep(delay)
        proc.kill()
    code = proc.wait(60)
    assert code in (0, -signal.SIGKILL), proc.stderr.read()
    return code


def test_a_trainer_killed_at_random_moments_resumes_to_the_uninterrupted_result(tmp_path):
    config = config_file(tmp_path, 12)
    reference = cli("train", "--config", str(config), "--out", str(tmp_path / "ref"), "--quiet")
    run = tmp_path / "run"
    rng = random.Random(20250611)
    plans = [
        ("time", rng.uniform(0.3, 2.5)),  # anywhere: start-up, set-up or the first episodes
        ("rows", 1, rng.uniform(0.0, 0.3)),  # during an episode, an evaluation or a CSV append
        ("write", f"checkpoint.pt:{rng.randint(1, 2)}"),  # inside a checkpoint write
        ("write", "metrics.csv:1"),  # inside the rewrite of the history at resume
        ("rows", rng.randint(1, 2), rng.uniform(0.0, 0.3)),
        ("write", "evaluations.csv:1"),
        ("write", f"checkpoint.pt:{rng.randint(1, 2)}"),
        ("write", "policy.pt:1"),  # after the last checkpoint, inside the final policy write
        ("write", "summary.json:1"),
    ]
    killed_at = []  # (plan, episodes in metrics.csv when it was killed)
    for plan in plans:
        if _run_until_killed(config, run, plan) == -signal.SIGKILL:
            killed_at.append((plan, _last_episode(run / "metrics.csv")))
    assert len(killed_at) >= 7, killed_at
    assert len({episode for _, episode in killed_at}) >= 4, killed_at  # spread over the run
    final = cli("train", "--config", str(config), "--out", str(run), "--resume", "--quiet")
    assert final.wait(120) == 0, final.stderr.read()
    assert reference.wait(120) == 0, reference.stderr.read()
    ref = tmp_path / "ref"
    for name in ("metrics.csv", "evaluations.csv"):
        assert (run / name).read_bytes() == (ref / name).read_bytes(), name
    mine, theirs = (torch.load(d / "policy.pt", weights_only=True) for d in (run, ref))
    assert mine.keys() == theirs.keys() and mine["config"] == theirs["config"]
    assert mine["q_net"].keys() == theirs["q_net"].keys()
    for key, tensor in mine["q_net"].items():
        assert torch.equal(tensor, theirs["q_net"][key]), key
    assert json.loads((run / "summary.json").read_text())["env_steps"] == 600
    assert not [p for p in run.rglob("*") if p.name.endswith(".tmp")]
