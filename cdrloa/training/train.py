"""Training runs: the DQN on VesselAvoid-v0 with metrics, evaluations, checkpoints and resume.

A run directory holds
- ``config.toml``: the resolved configuration (every agent and env setting spelled out);
- ``metrics.csv``: one row per training episode; ``evaluations.csv``: one row per greedy
  evaluation; ``tb/``: TensorBoard event files;
- ``checkpoint.pt``: the full training state after the last completed checkpoint interval,
  with the resolved settings it was trained with; ``policy.pt``: the final policy;
  ``summary.json``;
- ``.lock``: the lock file (see below).

``resume=True`` continues from ``checkpoint.pt``; the CSV rows written after that checkpoint
are dropped and recomputed, so a resumed run ends with exactly the files of an uninterrupted one.

Integrity (the files resume and reproduce read back):

- one trainer per directory: ``train`` holds an exclusive ``fcntl.flock`` on ``.lock`` while it
  runs (the kernel drops it when the process ends, however it ends); a second trainer is refused
  with ``RunLockedError`` naming the holder's pid, which the holder keeps in the file;
- every file but the two CSV logs is written whole through ``cdrloa.util.atomic`` (temp file, fsync,
  replace, folder fsync). The CSV logs are append-only; before every checkpoint they are fsynced,
  so the rows a checkpoint claims are on disk before it is. At a start they are rewritten
  atomically to the rows the checkpoint covers (header only for a new run): a crash during that
  rewrite leaves the old file;
- ``--resume`` refuses, before writing anything, when the settings differ from those stored in
  the checkpoint (or, for older checkpoints without them, from ``config.toml``; with neither it
  refuses), and when ``metrics.csv`` / ``evaluations.csv`` lack rows the checkpoint covers
  (``RunDirectoryError`` naming the file and the missing episodes);
- at every start, temp files of writers that died (SIGKILL, power cut) are removed.
"""

from __future__ import annotations

import csv
import inspect
import io
import json
import math
import os
import time
import tomllib
from collections.abc import Iterator
from contextlib import ExitStack, closing, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from .. import ENV_ID
from ..agent import DQN, EpisodeStats, configure_torch_threads
from ..agent.config import DQNConfig
from ..agent.dqn import CheckpointError
from ..control.rule_based import RuleBasedController
from ..env.reward import PAPER_TERMS, Reward, make_reward
from ..env.vessel_avoid import VesselAvoidEnv
from ..util.atomic import remove_stale_temp_files, write_bytes_atomic, write_text_atomic
from .config import ConfigError, TrainConfig, as_toml_data, read_toml, to_toml
from .evaluation import evaluate, run_episode
from .wrappers import Curriculum, EpisodeRecorder, StartNoise, fixed_scenario

METRIC_FIELDS = (
    "episode", "return", "steps", "reached", "collided", "final_distance", "path_length",
    "epsilon", "mean_loss", *(f"term_{t}" for t in PAPER_TERMS),
)  # fmt: skip
SELECTION_FIELDS = ("selection_success_rate", "selection_mean_return")
# With verification_starts: the perturbed starts an evaluation's policy was judged on
# (selection alone, or selection + verification) and its success and return over them.
ROBUST_FIELDS = ("robust_starts", "robust_success_rate", "robust_mean_return")
# Separate the selection and verification episodes' start perturbations from every other
# random stream (and from each other).
SELECTION_TAG = 0x5E1EC7
VERIFICATION_TAG = 0x7E21F1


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
    "episode", "success_rate", "reached_rate", "collided_rate", "mean_return",
    "mean_final_distance", "mean_path_length", "mean_terminal_speed", "mean_drift_fraction",
)  # fmt: skip


class RunDirectoryError(ValueError):
    """A run directory cannot be used as asked: a file that resume or reproduce reads back is
    damaged or disagrees with the checkpoint, or another trainer holds the directory. The
    message names the file."""


class RunLockedError(RunDirectoryError):
    """Another process is training in the run directory."""


@dataclass
class TrainResult:
    run_dir: Path
    agent: DQN
    first_success_episode: int | None
    reliable_success_episode: int | None
    final_success_rate: float


def resolved(config: TrainConfig) -> TrainConfig:
    """The configuration with every default written out."""
    signature = inspect.signature(VesselAvoidEnv.__init__).parameters
    env = {
        k: p.default
        for k, p in signature.items()
        if k not in ("self", "fmu_path", "render_mode") and p.default is not None
    }
    env.update({k: v for k, v in config.env.items() if v is not None})  # None: the default
    env = {k: list(v) if isinstance(v, tuple) else v for k, v in env.items()}
    agent = config.dqn_config().to_dict()
    agent.pop("seed")
    if agent["max_grad_norm"] is None:
        agent["max_grad_norm"] = math.inf  # "no clipping" in a form TOML can hold
    agent = {k: list(v) if isinstance(v, tuple) else v for k, v in agent.items()}
    return config.replace(env=env, agent=agent)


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
# Settings added after runs were written: a saved config without one ran as this value.
ADDED_SETTINGS = {f"agent.{name}": getattr(DQNConfig(), name) for name in (
    "prioritized_replay", "priority_alpha", "priority_beta", "priority_beta_steps",
    "lr_end", "lr_decay_steps", "policy_average", "mirror_augment")}  # fmt: skip


def check_same_run(run_dir: Path, config: TrainConfig, context: str, hint: str = "") -> None:
    """Raise unless ``run_dir/config.toml`` is ``config`` up to the episode budget (a continued
    run may be longer, or have another extension; every other setting must be the one it
    started with). Both sides are compared as TOML, as the file was written."""
    saved_path = Path(run_dir) / "config.toml"
    if not saved_path.exists():
        return
    hint = hint or f"Use another --out, or continue that run with --config {saved_path}"
    _check_settings(read_toml(saved_path), saved_path, config, context, hint)


def _check_settings(
    saved: dict, source: Path, config: TrainConfig, context: str, hint: str
) -> None:
    """Raise unless the settings ``saved`` (TOML data read from ``source``) are ``config`` up to
    the episode budget."""
    wanted = as_toml_data(resolved(config))
    changed = [
        f"{key}: {old!r} there, {new!r} here"
        for key, old, new in _differences(saved, wanted)
        if key not in BUDGET_KEYS
        and not (old is _MISSING and ADDED_SETTINGS.get(key, _MISSING) == new)
    ]
    if changed:
        raise ValueError(
            f"{context}: {source} was written by a run with other settings ("
            + "; ".join(changed)
            + "). "
            + hint
        )


def _check_checkpoint_settings(
    checkpoint: Path, stored: str | None, config: TrainConfig, context: str
) -> None:
    """Compare ``config`` with the settings stored in the checkpoint; a checkpoint from before
    they were stored can only be checked against config.toml (``check_same_run``), so without
    that file it is refused."""
    if stored is None:
        saved_path = checkpoint.parent / "config.toml"
        if not saved_path.exists():
            raise RunDirectoryError(
                f"{context}: {checkpoint} does not record the settings it was trained with (it "
                f"predates checkpoints that do) and {saved_path} is missing, so nothing says "
                "which run it continues. Restore config.toml, or start a new run in another --out"
            )
        return
    try:
        saved = tomllib.loads(stored)
    except tomllib.TOMLDecodeError as exc:
        raise CheckpointError(f"{checkpoint}: its stored settings are not TOML ({exc})") from None
    hint = "Use another --out, or resume it with the settings it was trained with"
    _check_settings(saved, checkpoint, config, context, hint)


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


def make_env(config: TrainConfig) -> gym.Env:
    return gym.make(ENV_ID, **config.env)


def reliable_episode(evaluations: list[dict], threshold: float, window: int) -> int | None:
    """Episode of the first evaluation that succeeds and is followed by window - 1 more."""
    ok = [e["success_rate"] >= threshold for e in evaluations]
    for i in range(len(ok) - window + 1):
        if all(ok[i : i + window]):
            return int(evaluations[i]["episode"])
    return None


LOCK_FILE = ".lock"


@contextmanager
def lock_run_dir(run_dir: str | Path) -> Iterator[Path]:
    """Hold an exclusive lock on ``run_dir`` (created if need be) while the block runs.

    ``fcntl.flock`` on ``run_dir/.lock``, non-blocking: if another process (or another open of
    the file in this one) holds it, ``RunLockedError`` names the holder's pid, which the holder
    writes into the file. The kernel releases the lock when its file is closed, so also when the
    holder is killed; the file itself stays (removing it would let two processes lock two
    different files of one name). flock works on local filesystems and, on Linux, NFS."""
    import fcntl

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / LOCK_FILE
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RunLockedError(
                f"{run_dir} is in use by another trainer (pid {_lock_holder(fd)}): one trainer "
                "per run directory. Wait for it to finish, or stop it and continue with "
                "--resume, or use another --out"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        try:
            yield run_dir
        finally:
            os.ftruncate(fd, 0)  # no stale pid for the next reader
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def _lock_holder(fd: int) -> str:
    """The pid in a held lock file; the holder writes it just after locking, so wait a little."""
    for _ in range(50):
        text = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
        if text.isdigit():
            return text
        time.sleep(0.01)
    return "unknown"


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
    rows expected the file is not read at all (a new run starts it afresh)."""
    header = _csv_line(fields)
    if not expected and not required:
        return header, []
    if not path.exists():
        rows = f" (rows for {_episodes_text(expected, step)})" if expected else ""
        raise RunDirectoryError(f"{path} is missing, but {claim}{rows}")
    try:
        data = path.read_bytes()
    except OSError as exc:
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


def _csv_numbers(line: bytes, n: int) -> list[float] | None:
    """The n numbers of one CSV row (the first an episode number), or None if it is not one."""
    try:
        values = next(csv.reader([line.decode("ascii")]))
        if len(values) != n or not values[0].isdigit():
            return None
        return [float(v) for v in values]
    except (UnicodeDecodeError, csv.Error, StopIteration, ValueError):
        return None


class _CsvLog:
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


def train(
    config: TrainConfig, run_dir: str | Path, *, resume: bool = False, progress: bool = True
) -> TrainResult:
    """Train ``config`` into ``run_dir`` (see the module docstring), holding its lock."""
    configure_torch_threads()
    run_dir = Path(run_dir)
    with lock_run_dir(run_dir):
        remove_stale_temp_files(run_dir)
        return _train(config, run_dir, resume, progress)


def _train(config: TrainConfig, run_dir: Path, resume: bool, progress: bool) -> TrainResult:
    checkpoint = run_dir / "checkpoint.pt"
    config = resolved(config)
    config_text = to_toml(config)
    done = 0
    if resume:
        if not checkpoint.exists():
            raise FileNotFoundError(f"--resume: no checkpoint at {checkpoint}")
        check_same_run(run_dir, config, "--resume")
        agent = DQN.load_checkpoint(checkpoint)
        _check_checkpoint_settings(checkpoint, agent.run_config, config, "--resume")
        done = agent.num_episodes
        if done > config.episodes + config.extra_episodes:  # before config.toml is rewritten
            raise ValueError(
                f"--resume: the checkpoint already holds {done} episodes, more "
                f"than the {config.episodes} asked for (+ {config.extra_episodes} extra)"
            )
    elif checkpoint.exists():
        raise FileExistsError(f"{run_dir} already holds a run; use --resume or another --out")
    # the history the checkpoint covers, checked before anything is written
    claim, every = f"{checkpoint} holds {done} episodes", config.eval_every
    fields = metric_fields(config)
    metrics_prefix, _ = read_history(
        run_dir / "metrics.csv", fields, list(range(1, done + 1)), claim, required=resume
    )
    eval_prefix, evaluations = read_history(
        run_dir / "evaluations.csv", eval_fields(config), list(range(every, done + 1, every)),
        claim, every, required=resume,
    )  # fmt: skip

    with ExitStack() as stack:
        # the envs before any file is written: bad [env] settings leave the directory as it was
        noisy_start = fixed_scenario(config, "start_noise") if any(config.start_noise) else None
        train_env = _make_train_env(config)
        if config.curriculum_episodes:
            train_env = Curriculum(train_env, config.curriculum_episodes, first_episode=done)
        if noisy_start is not None:
            train_env = StartNoise(train_env, noisy_start, *config.start_noise)
        env = stack.enter_context(closing(EpisodeRecorder(train_env)))
        eval_env = stack.enter_context(closing(_make_train_env(config)))
        write_text_atomic(run_dir / "config.toml", config_text)
        metrics = _CsvLog(run_dir / "metrics.csv", fields, metrics_prefix)
        stack.callback(metrics.close)
        eval_log = _CsvLog(run_dir / "evaluations.csv", eval_fields(config), eval_prefix)
        stack.callback(eval_log.close)
        if not resume:
            scale = env.unwrapped.observation_scale
            agent = DQN.from_env(env, config.dqn_config(), obs_scale=scale)
        guide = RuleBasedController.from_env(env).predict if config.guide == "rule_based" else None
        writer = _tensorboard(run_dir / "tb", purge_step=done)
        stack.callback(writer.close)
        bar = _progress(config.episodes, done, progress)
        stack.callback(bar.close)
        selector = None
        if config.selection_seeds:
            selector = PolicySelector(config, run_dir, evaluations)
            if resume:
                selector.restore(agent.attachments)
        start = time.perf_counter()
        steps_before = agent.num_timesteps
        limit = config.episodes + config.extra_episodes

        def ended(episode: int) -> bool:
            """The run ends after ``episode``: the budget, or past it the kept policy robust
            (judged at the budget's end and at each evaluation after it), or the limit."""
            if episode >= limit:
                return True
            judged = episode == config.episodes or episode % config.eval_every == 0
            return episode >= config.episodes and judged and selector.robust()

        def on_episode(stats: EpisodeStats) -> bool:
            episode = stats.episode + 1  # 1-based: episodes completed
            info = env.last_info
            row = {
                "episode": episode, "return": stats.episode_return, "steps": stats.length,
                "reached": int(env.reached), "collided": int(env.collided),
                "final_distance": info["distance_to_goal"], "path_length": info["path_length"],
                "epsilon": stats.epsilon, "mean_loss": stats.mean_loss,
                **{f"term_{k}": v for k, v in env.terms.items()},
            }  # fmt: skip
            metrics.write(row)
            _scalars(writer, "train", row, episode)
            if episode % config.eval_every == 0:
                results = evaluate(eval_env, agent.predict, config.eval_seeds)
                ev = _evaluation_row(episode, results)
                if selector is not None:
                    ev.update(selector.evaluate(agent, eval_env, ev, results))
                eval_log.write(ev)
                evaluations.append(ev)
                _scalars(writer, "eval", ev, episode)
            last = ended(episode)
            if episode % config.checkpoint_every == 0 or last:
                metrics.sync()  # the rows the checkpoint claims reach the disk before it does
                eval_log.sync()
                attachments = selector.attachments() if selector is not None else None
                agent.save_checkpoint(checkpoint, run_config=config_text, attachments=attachments)
            bar.update(1)
            bar.set_postfix(
                ret=f"{stats.episode_return:.0f}", eps=f"{stats.epsilon:.2f}",
                success=f"{evaluations[-1]['success_rate']:.2f}" if evaluations else "-",
            )  # fmt: skip
            return not last

        if not (done and ended(done)):  # a resumed run that had ended: nothing to train
            agent.learn(env, limit - done, callback=on_episode, guide=guide)
    elapsed = time.perf_counter() - start
    if selector is None or selector.best_episode is None:  # no evaluation to select by
        agent.save(run_dir / "policy.pt")
    else:
        agent.save(run_dir / "last_policy.pt")
        write_bytes_atomic(run_dir / "policy.pt", selector.best_path.read_bytes())

    successes = [e for e in evaluations if e["success_rate"] >= config.success_threshold]
    first = int(successes[0]["episode"]) if successes else None
    reliable = reliable_episode(evaluations, config.success_threshold, config.reliable_window)
    final = evaluations[-1]["success_rate"] if evaluations else 0.0
    summary = {
        "name": config.name, "seed": config.seed, "episodes": config.episodes,
        "extra_episodes": config.extra_episodes, "selection_target": config.selection_target,
        "episodes_trained": agent.num_episodes,
        "first_success_episode": first, "reliable_success_episode": reliable,
        "final_success_rate": final, "env_steps": agent.num_timesteps,
        "wall_seconds_this_session": round(elapsed, 2),
        "env_steps_per_second": round((agent.num_timesteps - steps_before) / max(elapsed, 1e-9), 1),
    }  # fmt: skip
    if selector is not None:
        kept = selector.best_row
        summary["selected_episode"] = selector.best_episode
        summary["selected_selection_success_rate"] = kept.get("selection_success_rate")
        # what training on past the budget waits for: success_threshold and selection_target
        summary["selected_meets_targets"] = selector.robust()
        if config.verification_starts and kept:
            summary["selected_robust_starts"] = int(kept["robust_starts"])
            summary["selected_robust_success_rate"] = kept["robust_success_rate"]
    write_text_atomic(run_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
    return TrainResult(run_dir, agent, first, reliable, final)


class PolicySelector:
    """Keeps the best policy seen at the evaluations: the evaluation's success rate first, the
    selection episodes' success rate second and their mean return third, the earlier evaluation
    on a tie. With ``verification_starts``, the second and third are over the selection and
    verification starts together for a policy that was verified (its evaluation succeeded and
    its selection episodes scored as well as the kept policy's), else over the selection
    starts. ``best_policy.pt`` is rewritten whenever it improves, and every checkpoint carries
    a copy (``attachments``), so a resumed run restores the best policy of the evaluations the
    checkpoint covers, which it recomputes from evaluations.csv."""

    def __init__(self, config: TrainConfig, run_dir: Path, evaluations: list[dict]):
        self.config, self.best_path = config, run_dir / "best_policy.pt"
        self.best_score, self.best_episode, self.best_row = (-math.inf,) * 3, None, {}
        for row in evaluations:
            self._consider(row)
        self._scenarios = self._perturbed_starts(config.selection_seeds, SELECTION_TAG, "start")
        self._verification = self._perturbed_starts(
            range(config.verification_starts), VERIFICATION_TAG, "verify"
        )

    def attachments(self) -> dict[str, bytes]:
        return {"best_policy": self.best_path.read_bytes()} if self.best_path.exists() else {}

    def restore(self, attachments: dict[str, bytes]) -> None:
        """The best policy as of the checkpoint (a later one may have been written since)."""
        if "best_policy" in attachments:
            write_bytes_atomic(self.best_path, attachments["best_policy"])
        elif self.best_episode is not None:
            raise RunDirectoryError(
                f"{self.best_path.parent / 'checkpoint.pt'} does not carry the best policy of "
                f"the evaluations it covers (episode {self.best_episode}); start the run again"
            )

    def robust(self) -> bool:
        """The kept policy meets the run's targets: its evaluation ``success_threshold``, its
        selection episodes ``selection_target``."""
        success, selection, _ = self.best_score
        c = self.config
        return success >= c.success_threshold and selection >= c.selection_target

    def _score(self, row: dict) -> tuple[float, float, float]:
        judged = "robust" if self.config.verification_starts else "selection"
        return (row["success_rate"], row[f"{judged}_success_rate"], row[f"{judged}_mean_return"])

    def _consider(self, row: dict) -> bool:
        score = self._score(row)
        if score > self.best_score:
            self.best_score, self.best_episode, self.best_row = score, int(row["episode"]), row
            return True
        return False

    def _perturbed_starts(self, seeds, tag: int, label: str) -> list | None:
        """One start-perturbed copy of the run's fixed scenario per seed, drawn from the
        stream ``tag``; None when the episodes start as the scenario says."""
        position, heading = self.config.selection_start_noise
        if position == 0 and heading == 0:
            return None
        from ..world.scenario import perturbed_start

        base = fixed_scenario(self.config, "selection_start_noise")
        return [perturbed_start(base, np.random.default_rng([seed, tag]), position, heading,
                                f"{base.name}-{label}-{seed}")
                for seed in seeds]  # fmt: skip

    def evaluate(self, agent: DQN, env: gym.Env, ev: dict, results) -> dict[str, float]:
        """The selection columns of evaluation row ``ev`` (whose episodes are ``results``);
        saves the policy when it is the best so far."""
        seeds = self.config.selection_seeds
        if self._scenarios is None and list(seeds) == list(self.config.eval_seeds):
            chosen = results  # the evaluation's own episodes
        elif self._scenarios is None:
            chosen = evaluate(env, agent.predict, seeds)
        else:
            chosen = [run_episode(env, agent.predict, seed, scenario=sc)
                      for seed, sc in zip(seeds, self._scenarios, strict=True)]  # fmt: skip
        row = {
            "selection_success_rate": float(np.mean([r.success for r in chosen])),
            "selection_mean_return": float(np.mean([r.episode_return for r in chosen])),
        }
        if self.config.verification_starts:
            screen = (ev["success_rate"], row["selection_success_rate"])
            if screen[0] >= self.config.success_threshold and screen >= self.best_score[:2]:
                chosen = chosen + [run_episode(env, agent.predict, seed, scenario=sc)
                                   for seed, sc in enumerate(self._verification)]  # fmt: skip
            row["robust_starts"] = len(chosen)
            row["robust_success_rate"] = float(np.mean([r.success for r in chosen]))
            row["robust_mean_return"] = float(np.mean([r.episode_return for r in chosen]))
        if self._consider({**ev, **row}):
            agent.save(self.best_path)
        return row


def _make_train_env(config: TrainConfig) -> gym.Env:
    """``make_env``, with the env's own plain ValueError/TypeError/OverflowError for a bad setting
    turned into a ``ConfigError`` (bad input); its more specific errors (a scenario file, the
    FMU) pass as they are."""
    try:
        return make_env(config)
    except (ValueError, TypeError, OverflowError) as exc:
        if type(exc) not in (ValueError, TypeError, OverflowError):
            raise
        raise ConfigError(f"[env] settings: {exc}") from None


def train_or_reuse(config: TrainConfig, run_dir: str | Path, *, progress: bool = False) -> Path:
    """The run directory of ``config`` trained to its budget: a finished run (summary and
    policy present) is reused, a shorter one continued, a longer one refused. Settings are not
    compared here; call ``check_same_run`` first.

    Without a checkpoint (a fresh clone holds the text outputs and policies, not checkpoints)
    the run is trained again from the start, which gives the same result: training is
    deterministic and resume-equivalent."""
    run_dir = Path(run_dir)
    summary = run_dir / "summary.json"
    if summary.exists():
        saved = read_summary(summary)
        done = saved["episodes"]
        if done > config.episodes:
            raise ValueError(
                f"{run_dir} was trained for {done} episodes, more than the {config.episodes} "
                "asked for; use another --out"
            )
        extension = [saved.get(k, 0) for k in BUDGET_KEYS[1:]]  # none before they existed
        same = extension == [getattr(config, k) for k in BUDGET_KEYS[1:]]
        if done == config.episodes and same and (run_dir / "policy.pt").exists():
            return run_dir
    resume = (run_dir / "checkpoint.pt").exists()
    return train(config, run_dir, resume=resume, progress=progress).run_dir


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


def _evaluation_row(episode: int, results) -> dict[str, Any]:
    def mean(attr):
        return float(np.mean([getattr(r, attr) for r in results]))

    return {
        "episode": episode,
        "success_rate": float(np.mean([r.success for r in results])),
        "reached_rate": mean("reached"),
        "collided_rate": mean("collided"),
        "mean_return": mean("episode_return"),
        "mean_final_distance": mean("final_distance"),
        "mean_path_length": mean("path_length"),
        "mean_terminal_speed": mean("terminal_speed"),
        "mean_drift_fraction": mean("drift_fraction"),
    }


def _tensorboard(path: Path, purge_step: int):
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(path), purge_step=purge_step if purge_step else None)


def _scalars(writer, prefix: str, row: dict, step: int) -> None:
    for key, value in row.items():
        if key != "episode" and value == value:  # skip NaN (no update yet)
            writer.add_scalar(f"{prefix}/{key}", float(value), step)


def _progress(total: int, initial: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, disable=not enabled, unit="ep", dynamic_ncols=True)
