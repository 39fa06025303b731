"""The run-directory format: what a training run writes and what resume, export, reproduce and
sweep read back. Importing it loads no torch, gymnasium or fmpy.

A run directory holds
- ``config.toml`` (``CONFIG``): the resolved configuration (every agent and env setting spelled
  out);
- ``metrics.csv`` (``METRICS``): one row per training episode; ``evaluations.csv``
  (``EVALUATIONS``): one row per greedy evaluation; ``tb/``: TensorBoard event files. A
  committed long run may hold them compressed (``metrics.csv.gz``, ``evaluations.csv.gz``):
  the readers here read those when the plain file is absent (training writes plain CSV);
- ``checkpoint.pt`` (``CHECKPOINT``): the full training state after the last completed
  checkpoint interval, with the resolved settings it was trained with; ``policy.pt``
  (``POLICY``): the kept policy; ``last_policy.pt`` and ``best_policy.pt`` when the run selects
  its policy; ``summary.json`` (``SUMMARY``);
- ``.lock`` (``LOCK_FILE``): the lock file (see ``lock_run_dir``).

Integrity (the files resume and reproduce read back):

- one trainer per directory: a trainer holds an exclusive ``fcntl.flock`` on ``.lock`` while it
  runs (the kernel drops it when the process ends, however it ends); a second trainer is refused
  with ``RunLockedError`` naming the holder's pid, which the holder keeps in the file. The
  export and sweep commands lock their ``--out`` folder the same way (``lock_run_dir``). A
  ``.lock`` that is a symbolic or hard link is refused, never followed or truncated;
- every file but the two CSV logs is written whole through ``cdrloa.util.atomic`` (temp file,
  fsync, replace, folder fsync). The CSV logs are append-only (``CsvLog``); before every
  checkpoint they are fsynced, so the rows a checkpoint claims are on disk before it is. At a
  start they are rewritten atomically to the rows the checkpoint covers (``read_history``;
  header only for a new run): a crash during that rewrite leaves the old file;
- a log that lacks rows the checkpoint covers, or holds a damaged one, is refused
  (``RunDirectoryError`` naming the file and the missing episodes).
"""

from __future__ import annotations

import csv
import gzip
import io
import json
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from ..env.reward import PAPER_TERMS, Reward, make_reward
from ..util.atomic import write_bytes_atomic
from .config import TrainConfig, as_toml_data, read_toml, resolved

CONFIG = "config.toml"
METRICS = "metrics.csv"
EVALUATIONS = "evaluations.csv"
CHECKPOINT = "checkpoint.pt"
POLICY = "policy.pt"  # the kept policy
LAST_POLICY = "last_policy.pt"  # the last weights, when the run selects its policy
BEST_POLICY = "best_policy.pt"  # the best so far, while a selecting run trains
SUMMARY = "summary.json"
TENSORBOARD = "tb"
LOCK_FILE = ".lock"

METRIC_FIELDS = (
    "episode",
    "return",
    "steps",
    "reached",
    "collided",
    "final_distance",
    "path_length",
    "epsilon",
    "mean_loss",
    *(f"term_{t}" for t in PAPER_TERMS),
)
SELECTION_FIELDS = ("selection_success_rate", "selection_mean_return")
# With verification_starts: the perturbed starts an evaluation's policy was judged on
# (selection alone, or selection + verification) and its success and return over them.
ROBUST_FIELDS = ("robust_starts", "robust_success_rate", "robust_mean_return")


def eval_fields(config: TrainConfig) -> tuple[str, ...]:
    """``EVAL_FIELDS``, and the selection (and verification) columns when the run selects its
    policy."""
    if not config.selection_seeds:
        return EVAL_FIELDS
    robust = ROBUST_FIELDS if config.verification_starts else ()
    return (*EVAL_FIELDS, *SELECTION_FIELDS, *robust)


def metric_fields(config: TrainConfig) -> tuple[str, ...]:
    """``METRIC_FIELDS`` and a column for each shaping term the run's reward weights."""
    reward = _reward_of(config.env)
    extra = reward.term_names[len(PAPER_TERMS) :] if reward is not None else ()
    return (*METRIC_FIELDS, *(f"term_{t}" for t in extra))


EVAL_FIELDS = (
    "episode",
    "success_rate",
    "reached_rate",
    "collided_rate",
    "mean_return",
    "mean_final_distance",
    "mean_path_length",
    "mean_terminal_speed",
    "mean_drift_fraction",
)


class RunDirectoryError(ValueError):
    """A run directory cannot be used as asked: a file that resume or reproduce reads back is
    damaged or disagrees with the checkpoint, or another trainer holds the directory. The
    message names the file."""


class RunLockedError(RunDirectoryError):
    """Another process is training in the run directory."""


def _reward_of(env: dict) -> Reward | None:
    """The reward an [env] table asks for; None for a bad setting, which the env refuses with
    its own message when it is built."""
    try:
        return make_reward(env.get("reward", "basic"), env.get("reward_weights"))
    except (ValueError, TypeError):
        return None


# What a run may change when it is continued: the training before the budget's end does not
# depend on them, so a continued run equals one started with the new values.
BUDGET_KEYS = ("episodes", "extra_episodes", "selection_target")


def check_same_run(run_dir: Path, config: TrainConfig, context: str, hint: str = "") -> None:
    """Raise unless ``run_dir/config.toml`` is ``config`` up to the episode budget (a continued
    run may be longer, or have another extension; every other setting must be the one it
    started with). Both sides are compared as TOML, as the file was written."""
    saved_path = Path(run_dir) / "config.toml"
    if not saved_path.exists():
        return
    hint = hint or f"Use another --out, or continue that run with --config {saved_path}"
    check_settings(read_toml(saved_path), saved_path, config, context, hint)


def check_settings(saved: dict, source: Path, config: TrainConfig, context: str, hint: str) -> None:
    """Raise unless the settings ``saved`` (TOML data read from ``source``) are ``config`` up to
    the episode budget."""
    wanted = as_toml_data(resolved(config))
    changed = [
        f"{key}: {old!r} there, {new!r} here"
        for key, old, new in _differences(saved, wanted)
        if key not in BUDGET_KEYS
    ]
    if changed:
        raise RunDirectoryError(
            f"{context}: {source} was written by a run with other settings ("
            + "; ".join(changed)
            + "). "
            + hint
        )


_MISSING = "<not set>"


def _differences(a: dict, b: dict, prefix: str = "") -> list[tuple[str, Any, Any]]:
    """(dotted key, value in a, value in b) for every leaf where two nested dicts differ."""
    out = []
    for key in sorted(set(a) | set(b)):
        x, y = a.get(key, _MISSING), b.get(key, _MISSING)
        if isinstance(x, dict) and isinstance(y, dict):
            out += _differences(x, y, f"{prefix}{key}.")
        elif not _same(x, y):
            out.append((prefix + key, x, y))
    return out


def _same(x: Any, y: Any) -> bool:
    """Equality in which NaN equals NaN, also inside lists."""
    if isinstance(x, list) and isinstance(y, list):
        return len(x) == len(y) and all(_same(a, b) for a, b in zip(x, y, strict=True))
    return x == y or (x != x and y != y)


def reliable_episode(evaluations: list[dict], threshold: float, window: int) -> int | None:
    """Episode of the first evaluation that succeeds and is followed by window - 1 more."""
    ok = [e["success_rate"] >= threshold for e in evaluations]
    for i in range(len(ok) - window + 1):
        if all(ok[i : i + window]):
            return int(evaluations[i]["episode"])
    return None


TRAINER_HINT = (
    "one trainer per run directory. Wait for it to finish, or stop it and continue with "
    "--resume, or use another --out"
)


@contextmanager
def lock_run_dir(
    run_dir: str | Path, *, role: str = "trainer", hint: str = TRAINER_HINT
) -> Iterator[Path]:
    """Hold an exclusive lock on ``run_dir`` (created if need be) while the block runs.

    ``fcntl.flock`` on ``run_dir/.lock``, non-blocking: if another process (or another open of
    the file in this one) holds it, ``RunLockedError`` names the holder's pid and ``role``
    (``trainer``; ``export``, ``sweep``: the other commands that write a folder use this lock
    too), which the holder writes into the file, followed by ``hint`` (what to do). The kernel
    releases the lock when its file is closed, so also when the holder is killed; the file
    itself stays (removing it would let two processes lock two different files of one name).
    flock works on local filesystems and, on Linux, NFS.

    The lock file is opened without following a symbolic link (``O_NOFOLLOW``) and must be a
    regular file with one name: a ``.lock`` planted as a link to another file is refused with
    ``RunDirectoryError`` naming it, never truncated."""
    import fcntl

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / LOCK_FILE
    fd = _open_lock_file(path)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid, holder = _lock_holder(fd)
            raise RunLockedError(
                f"{run_dir} is in use by another {holder or role} (pid {pid}): {hint}"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()} {role}\n".encode(), 0)
        try:
            yield run_dir
        finally:
            os.ftruncate(fd, 0)  # no stale pid for the next reader
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def remove_if_only_lock(folder: Path) -> None:
    """A command refused in a folder it created leaves no folder behind: ``folder`` goes if
    all it holds is the lock file (left by ``lock_run_dir``)."""
    try:
        if [p.name for p in folder.iterdir()] == [LOCK_FILE]:
            (folder / LOCK_FILE).unlink()
            folder.rmdir()
    except OSError:
        pass


def _open_lock_file(path: Path) -> int:
    """The lock file, opened read-write (created if missing): never through a symbolic link,
    and only a regular file that has no other name (a hard link to another file would be
    truncated with it)."""
    import stat

    flags = os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW | os.O_NONBLOCK
    try:
        fd = os.open(path, flags, 0o666)
    except OSError as exc:
        if path.is_symlink():
            raise RunDirectoryError(
                f"{path} is a symbolic link (to {os.readlink(path)}): the lock file must be a "
                "plain file, and it is never followed; remove the link"
            ) from None
        raise RunDirectoryError(f"{path}: cannot open the lock file: {exc.strerror}") from None
    info = os.fstat(fd)
    problem = (
        "is not a regular file"
        if not stat.S_ISREG(info.st_mode)
        else f"has {info.st_nlink} hard links"
        if info.st_nlink > 1
        else None
    )
    if problem:
        os.close(fd)
        raise RunDirectoryError(
            f"{path} {problem}: the lock file must be a plain file of its own (it is "
            "truncated when locked); remove it"
        )
    return fd


def _lock_holder(fd: int) -> tuple[str, str]:
    """(pid, role) in a held lock file; the holder writes them just after locking, so wait a
    little. An older holder wrote the pid alone."""
    for _ in range(50):
        fields = os.pread(fd, 64, 0).decode("ascii", "replace").split()
        if fields and fields[0].isdigit():
            return fields[0], " ".join(fields[1:2])
        time.sleep(0.01)
    return "unknown", ""


def _csv_line(values) -> bytes:
    buffer = io.StringIO()
    csv.writer(buffer).writerow(values)  # as csv.DictWriter writes it: "\r\n"-terminated
    return buffer.getvalue().encode()


def _episodes_text(episodes: list[int], step: int = 1) -> str:
    """``episode 4``, ``episodes 3–6``, ``episodes 10–60 (every 10)``, ``episodes 3–6, 9``."""
    runs: list[list[int]] = []
    for e in episodes:
        if runs and e - runs[-1][-1] == step:
            runs[-1].append(e)
        else:
            runs.append([e])
    parts = [str(r[0]) if len(r) == 1 else f"{r[0]}–{r[-1]}" for r in runs]
    if len(parts) > 6:
        parts = [*parts[:3], "...", *parts[-2:]]
    every = f" (every {step})" if step > 1 and any(len(r) > 1 for r in runs) else ""
    return ("episode " if len(episodes) == 1 else "episodes ") + ", ".join(parts) + every


def read_evaluations(run_dir: Path, config: TrainConfig) -> list[dict[str, float]]:
    """The evaluation rows of the finished run ``config`` in ``run_dir``: exactly those its
    budget implies (one every ``eval_every`` episodes), else ``RunDirectoryError`` naming the
    file."""
    every, episodes = config.eval_every, config.episodes
    claim = f"the run was trained for {episodes} episodes with an evaluation every {every}"
    expected = list(range(every, episodes + 1, every))
    path = Path(run_dir) / "evaluations.csv"
    return read_history(path, eval_fields(config), expected, claim, every)[1]


def read_history(
    path: Path,
    fields: tuple[str, ...],
    expected: list[int],
    claim: str,
    step: int = 1,
    *,
    required: bool = True,
) -> tuple[bytes, list[dict[str, float]]]:
    """The header and the rows for the ``expected`` episodes of a CSV log: the exact bytes of
    the file, and the rows as numbers. Rows after them (written after the checkpoint) and a
    torn last line are dropped; a missing file, another header, a damaged row among them or
    missing rows raise ``RunDirectoryError`` naming the file and the episodes (``claim`` says
    what needs them, e.g. "checkpoint.pt holds 60 episodes"). With ``required=False`` and no
    rows expected the file is not read at all (a new run starts it afresh). Without ``path``,
    its compressed form ``path.gz`` is read, if there is one."""
    header = _csv_line(fields)
    if not expected and not required:
        return header, []
    compressed = gzipped(path)
    if not path.exists() and not compressed.exists():
        rows = f" (rows for {_episodes_text(expected, step)})" if expected else ""
        raise RunDirectoryError(f"{path} is missing, but {claim}{rows}")
    if not path.exists():
        path = compressed
    try:
        data = read_log(path)
    except (OSError, EOFError, gzip.BadGzipFile) as exc:
        raise RunDirectoryError(f"{path}: cannot read it: {exc}") from None
    lines = data.splitlines(keepends=True)
    if not lines or lines[0] != header:
        found = lines[0][:200].decode("utf-8", "replace").strip() if lines else "an empty file"
        raise RunDirectoryError(
            f"{path}, line 1: expected the header {header.decode().strip()!r}, found {found!r}"
        )
    kept: list[bytes] = []
    rows: list[dict[str, float]] = []
    present: set[int] = set()
    in_order = True
    for lineno, line in enumerate(lines[1:], start=2):
        complete = line.endswith(b"\n")
        values = _csv_numbers(line, len(fields)) if complete else None
        if values is None:
            if len(kept) == len(expected) or (not complete and lineno == len(lines)):
                break  # after the rows needed, or torn by a crash mid-append
            raise RunDirectoryError(
                f"{path}, line {lineno}: a damaged row ({line[:80]!r}); {claim}, so the rows up "
                "to there must be intact"
            )
        episode = int(values[0])
        present.add(episode)
        if len(kept) < len(expected):
            in_order = in_order and episode == expected[len(kept)]
            if in_order:
                kept.append(line)
                rows.append(dict(zip(fields, values, strict=True)))
    if len(kept) < len(expected):
        missing = [e for e in expected if e not in present]
        what = (
            f"holds no rows for {_episodes_text(missing, step)}"
            if missing
            else f"holds the rows for {_episodes_text(expected, step)} out of order"
        )
        raise RunDirectoryError(
            f"{path} {what}, but {claim}. Continuing would lose them: restore the file, or "
            "start the run again in another --out"
        )
    return b"".join([header, *kept]), rows


def gzipped(path: Path) -> Path:
    """Where a log's compressed form is: ``metrics.csv`` -> ``metrics.csv.gz``."""
    return path.with_name(path.name + ".gz")


def read_log(path: Path) -> bytes:
    """The bytes of a CSV log, decompressed when ``path`` ends in ``.gz``."""
    data = path.read_bytes()
    return gzip.decompress(data) if path.suffix == ".gz" else data


def open_log(path: str | os.PathLike) -> io.TextIOBase:
    """A CSV log of a run for reading as text (``csv.DictReader(open_log(...))``): the plain
    file, or its ``.gz`` when the plain one is absent (``FileNotFoundError`` naming the plain
    one when neither is there)."""
    path = Path(path)
    if not path.exists() and gzipped(path).exists():
        return io.TextIOWrapper(gzip.open(gzipped(path)), encoding="utf-8", newline="")
    return path.open(encoding="utf-8", newline="")


def _csv_numbers(line: bytes, n: int) -> list[float] | None:
    """The n numbers of one CSV row (the first an episode number), or None if it is not one."""
    try:
        values = next(csv.reader([line.decode("ascii")]))
        if len(values) != n or not values[0].isdigit():
            return None
        return [float(v) for v in values]
    except (UnicodeDecodeError, csv.Error, StopIteration, ValueError):
        return None


class CsvLog:
    """Append-only CSV log. It starts from ``prefix`` (header and the rows the checkpoint
    covers), rewritten atomically; ``sync`` makes the rows durable before a checkpoint."""

    def __init__(self, path: Path, fields: tuple[str, ...], prefix: bytes):
        self.path, self.fields = path, fields
        write_bytes_atomic(path, prefix)
        self.file = path.open("a", newline="")
        self.writer = csv.DictWriter(self.file, fieldnames=fields)

    def write(self, row: dict) -> None:
        self.writer.writerow(row)
        self.file.flush()

    def sync(self) -> None:
        self.file.flush()
        os.fsync(self.file.fileno())

    def close(self) -> None:
        self.file.close()


def read_summary(path: Path) -> dict[str, Any]:
    """A run's ``summary.json``; ``RunDirectoryError`` naming it if it is not one."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise RunDirectoryError(
            f"{path}: not a readable run summary ({type(exc).__name__}: {exc}). It is written "
            "last, whole; delete it and the run is finished again from its checkpoint"
        ) from None
    episodes = data.get("episodes") if isinstance(data, dict) else None
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise RunDirectoryError(
            f"{path}: not a run summary: 'episodes' is {episodes!r}, expected a positive "
            "integer. Delete it and the run is finished again from its checkpoint"
        )
    return data
