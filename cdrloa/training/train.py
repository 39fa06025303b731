"""Training runs: the DQN on VesselAvoid-v0 with metrics, evaluations, checkpoints and resume.

``train(config, run_dir)`` trains a run into its directory (the format is
``cdrloa.training.rundir``'s): it writes the resolved ``config.toml``, appends a row to
``metrics.csv`` after every episode and one to ``evaluations.csv`` after every greedy evaluation
(one every ``eval_every`` episodes, with the policy selection's episodes when the run selects
its policy), saves ``checkpoint.pt`` every ``checkpoint_every`` episodes and at the end, then
the policies and ``summary.json``.

``resume=True`` continues from ``checkpoint.pt``; the CSV rows written after that checkpoint
are dropped and recomputed, so a resumed run ends with exactly the files of an uninterrupted one.
``--resume`` refuses, before writing anything, when the settings differ from those stored in
the checkpoint or in ``config.toml``, and when the logs lack rows the checkpoint covers
(``RunDirectoryError``: bad input, exit 2 on the command line). A run stopped before its first
checkpoint has nothing to continue from: ``--resume`` starts it again from episode 0 (after
checking its ``config.toml``), which gives the files an uninterrupted run gives; where no run
was started at all, ``--resume`` is refused. At every start, temp files of writers that died
(SIGKILL, power cut) are removed.

``train_or_reuse`` reuses a finished run, continues a shorter one and trains a missing one.
"""

from __future__ import annotations

import json
import logging
import time
import tomllib
from contextlib import ExitStack, closing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from .. import ENV_ID
from ..agent import DQN, EpisodeStats, configure_torch_threads
from ..agent.dqn import CheckpointError
from ..control.rule_based import RuleBasedController
from ..util.atomic import remove_stale_temp_files, write_bytes_atomic, write_text_atomic
from .config import ConfigError, TrainConfig, resolved, to_toml
from .evaluation import evaluate
from .rundir import (
    BUDGET_KEYS,
    CHECKPOINT,
    CONFIG,
    EVALUATIONS,
    LAST_POLICY,
    METRICS,
    POLICY,
    SUMMARY,
    TENSORBOARD,
    CsvLog,
    RunDirectoryError,
    check_same_run,
    check_settings,
    eval_fields,
    lock_run_dir,
    metric_fields,
    read_history,
    read_summary,
    reliable_episode,
    remove_if_only_lock,
)
from .selection import PolicySelector
from .wrappers import Curriculum, EpisodeRecorder, StartNoise, fixed_scenario

logger = logging.getLogger(__name__)


@dataclass
class TrainResult:
    run_dir: Path
    agent: DQN
    first_success_episode: int | None
    reliable_success_episode: int | None
    final_success_rate: float


def make_env(config: TrainConfig) -> gym.Env:
    return gym.make(ENV_ID, **config.env)


def _check_checkpoint_settings(
    checkpoint: Path, stored: str | None, config: TrainConfig, context: str
) -> None:
    """Compare ``config`` with the settings stored in the checkpoint."""
    if stored is None:
        raise RunDirectoryError(
            f"{context}: {checkpoint} does not record the settings it was trained with, so "
            "nothing says which run it continues; start a new run in another --out"
        )
    try:
        saved = tomllib.loads(stored)
    except tomllib.TOMLDecodeError as exc:
        raise CheckpointError(f"{checkpoint}: its stored settings are not TOML ({exc})") from None
    hint = "Use another --out, or resume it with the settings it was trained with"
    check_settings(saved, checkpoint, config, context, hint)


def train(
    config: TrainConfig, run_dir: str | Path, *, resume: bool = False, progress: bool = True
) -> TrainResult:
    """Train ``config`` into ``run_dir`` (see the module docstring), holding its lock. A
    ``method = "distill"`` config is trained by ``cdrloa.training.student``."""
    run_dir = Path(run_dir)
    created = not run_dir.exists()
    try:
        if config.method == "distill":
            from .student import train_student

            return train_student(config, run_dir, resume=resume, progress=progress)
        return _train(config, run_dir, resume, progress)
    except BaseException:
        if created:  # a run refused before it wrote anything leaves no folder behind
            remove_if_only_lock(run_dir)
        raise


def _train(config: TrainConfig, run_dir: Path, resume: bool, progress: bool) -> TrainResult:
    configure_torch_threads()
    with lock_run_dir(run_dir):
        remove_stale_temp_files(run_dir)
        config = resolved(config)
        agent, done = _resumed(config, run_dir) if resume else _fresh(run_dir)
        # the history the checkpoint covers, checked before anything is written (a run
        # restarted for want of a checkpoint has none)
        from_checkpoint = agent is not None
        metrics_prefix, eval_prefix, evaluations = _history(config, run_dir, done, from_checkpoint)
        with ExitStack() as stack:
            session = _Session(config, run_dir, agent, done, evaluations, stack)
            session.open(metrics_prefix, eval_prefix, progress)
            session.run()
        _save_policies(run_dir, session.agent, session.selector)
        return _finish(config, run_dir, session)


def _fresh(run_dir: Path) -> tuple[None, int]:
    """A new run: refused where a run already is."""
    if (run_dir / CHECKPOINT).exists():
        raise RunDirectoryError(
            f"{run_dir} already holds a run ({CHECKPOINT}): continue it with --resume, or use "
            "another --out"
        )
    return None, 0


def _resumed(config: TrainConfig, run_dir: Path) -> tuple[DQN | None, int]:
    """The agent of the checkpoint to continue and its episodes, once its settings are checked
    against ``config`` and the budget still has room.

    A run killed before its first checkpoint has a ``config.toml`` (and perhaps some log rows)
    but nothing to continue from: it is started again from episode 0 (``(None, 0)``), which
    gives the files an uninterrupted run gives (training is deterministic), once its settings
    are checked against ``config.toml``. With no run there at all, ``--resume`` is refused."""
    checkpoint = run_dir / CHECKPOINT
    if not checkpoint.exists():
        if not (run_dir / CONFIG).exists():
            raise RunDirectoryError(
                f"--resume: no checkpoint at {checkpoint}, and no run was started in {run_dir}; "
                "drop --resume to start one"
            )
        check_same_run(run_dir, config, "--resume")
        logger.warning(
            "--resume: %s has no checkpoint yet (the run stopped before its first one): "
            "starting it again from episode 0, which gives the same files",
            run_dir,
        )
        return None, 0
    check_same_run(run_dir, config, "--resume")
    agent = DQN.load_checkpoint(checkpoint)
    _check_checkpoint_settings(checkpoint, agent.run_config, config, "--resume")
    done = agent.num_episodes
    if done > config.episodes + config.extra_episodes:  # before config.toml is rewritten
        raise RunDirectoryError(
            f"--resume: the checkpoint already holds {done} episodes, more "
            f"than the {config.episodes} asked for (+ {config.extra_episodes} extra)"
        )
    return agent, done


def _history(
    config: TrainConfig, run_dir: Path, done: int, resume: bool
) -> tuple[bytes, bytes, list[dict[str, float]]]:
    """The CSV logs' bytes up to the checkpoint's ``done`` episodes (a new run: headers) and the
    evaluation rows among them; ``RunDirectoryError`` when a log lacks rows it covers."""
    claim, every = f"{run_dir / CHECKPOINT} holds {done} episodes", config.eval_every
    metrics_prefix, _ = read_history(
        run_dir / METRICS,
        metric_fields(config),
        list(range(1, done + 1)),
        claim,
        required=resume,
    )
    eval_prefix, evaluations = read_history(
        run_dir / EVALUATIONS,
        eval_fields(config),
        list(range(every, done + 1, every)),
        claim,
        every,
        required=resume,
    )
    return metrics_prefix, eval_prefix, evaluations


def _training_env(config: TrainConfig, done: int) -> gym.Env:
    """The env the agent learns in: the run's env, with the curriculum (resumed at episode
    ``done``) and the start noise when the run asks for them."""
    noisy_start = fixed_scenario(config, "start_noise") if any(config.start_noise) else None
    env = _make_train_env(config)
    if config.curriculum_episodes:
        env = Curriculum(env, config.curriculum_episodes, first_episode=done)
    if noisy_start is not None:
        env = StartNoise(env, noisy_start, *config.start_noise)
    return EpisodeRecorder(env)


class _Session:
    """One training session: the envs, the logs, the agent and the policy selection, and what
    happens after each episode (``on_episode``: the metrics row, the evaluation, the
    checkpoint)."""

    def __init__(self, config, run_dir, agent, done, evaluations, stack: ExitStack):
        self.config, self.run_dir, self.agent, self.done = config, run_dir, agent, done
        self.evaluations, self.stack = evaluations, stack
        self.config_text = to_toml(config)
        self.limit = config.episodes + config.extra_episodes
        self.selector: PolicySelector | None = None
        self.resumed = agent is not None

    def open(self, metrics_prefix: bytes, eval_prefix: bytes, progress: bool) -> None:
        """The envs first: bad [env] settings leave the directory as it was; then config.toml,
        the logs (rewritten to their prefixes), the agent of a new run and the rest."""
        config, run_dir, stack = self.config, self.run_dir, self.stack
        self.env = stack.enter_context(closing(_training_env(config, self.done)))
        self.eval_env = stack.enter_context(closing(_make_train_env(config)))
        write_text_atomic(run_dir / CONFIG, self.config_text)
        self.metrics = CsvLog(run_dir / METRICS, metric_fields(config), metrics_prefix)
        stack.callback(self.metrics.close)
        self.eval_log = CsvLog(run_dir / EVALUATIONS, eval_fields(config), eval_prefix)
        stack.callback(self.eval_log.close)
        if self.agent is None:
            scale = self.env.unwrapped.observation_scale
            self.agent = DQN.from_env(self.env, config.dqn_config(), obs_scale=scale)
        guide = config.guide == "rule_based"
        self.guide = RuleBasedController.from_env(self.env).predict if guide else None
        self.writer = _tensorboard(run_dir / TENSORBOARD, purge_step=self.done)
        stack.callback(self.writer.close)
        self.bar = _progress(config.episodes, self.done, progress)
        stack.callback(self.bar.close)
        if config.selection_seeds:
            self.selector = PolicySelector(config, run_dir, self.evaluations)
            if self.resumed:
                self.selector.restore(self.agent.attachments)

    def run(self) -> None:
        self.started = time.perf_counter()
        self.steps_before = self.agent.num_timesteps
        if not (self.done and self.ended(self.done)):  # a resumed run that had ended: no more
            self.agent.learn(
                self.env, self.limit - self.done, callback=self.on_episode, guide=self.guide
            )
        self.elapsed = time.perf_counter() - self.started

    def ended(self, episode: int) -> bool:
        """The run ends after ``episode``: the budget, or past it the kept policy robust
        (judged at the budget's end and at each evaluation after it), or the limit."""
        config = self.config
        if episode >= self.limit:
            return True
        judged = episode == config.episodes or episode % config.eval_every == 0
        return episode >= config.episodes and judged and self.selector.robust()

    def on_episode(self, stats: EpisodeStats) -> bool:
        """After each training episode; False ends the training."""
        episode = stats.episode + 1  # 1-based: episodes completed
        self._log_episode(episode, stats)
        if episode % self.config.eval_every == 0:
            self._evaluate(episode)
        last = self.ended(episode)
        if episode % self.config.checkpoint_every == 0 or last:
            self._checkpoint()
        self.bar.update(1)
        success = self.evaluations[-1]["success_rate"] if self.evaluations else None
        self.bar.set_postfix(
            ret=f"{stats.episode_return:.0f}",
            eps=f"{stats.epsilon:.2f}",
            success="-" if success is None else f"{success:.2f}",
        )
        return not last

    def _log_episode(self, episode: int, stats: EpisodeStats) -> None:
        env, info = self.env, self.env.last_info
        row = {
            "episode": episode,
            "return": stats.episode_return,
            "steps": stats.length,
            "reached": int(env.reached),
            "collided": int(env.collided),
            "final_distance": info["distance_to_goal"],
            "path_length": info["path_length"],
            "epsilon": stats.epsilon,
            "mean_loss": stats.mean_loss,
            **{f"term_{k}": v for k, v in env.terms.items()},
        }
        self.metrics.write(row)
        _scalars(self.writer, "train", row, episode)

    def _evaluate(self, episode: int) -> None:
        """The greedy evaluation (and the selection episodes) after ``episode``."""
        results = evaluate(self.eval_env, self.agent.predict, self.config.eval_seeds)
        row = _evaluation_row(episode, results)
        if self.selector is not None:
            row.update(self.selector.evaluate(self.agent, self.eval_env, row, results))
        self.eval_log.write(row)
        self.evaluations.append(row)
        _scalars(self.writer, "eval", row, episode)

    def _checkpoint(self) -> None:
        self.metrics.sync()  # the rows the checkpoint claims reach the disk before it does
        self.eval_log.sync()
        attachments = self.selector.attachments() if self.selector is not None else None
        self.agent.save_checkpoint(
            self.run_dir / CHECKPOINT, run_config=self.config_text, attachments=attachments
        )


def _save_policies(run_dir: Path, agent: DQN, selector: PolicySelector | None) -> None:
    """``policy.pt``: the last weights, or the selected policy (the last as last_policy.pt)."""
    if selector is None or selector.best_episode is None:  # no evaluation to select by
        agent.save(run_dir / POLICY)
    else:
        agent.save(run_dir / LAST_POLICY)
        write_bytes_atomic(run_dir / POLICY, selector.best_path.read_bytes())


def _finish(config: TrainConfig, run_dir: Path, session: _Session) -> TrainResult:
    """``summary.json`` (written last) and the result."""
    agent, evaluations, selector = session.agent, session.evaluations, session.selector
    successes = [e for e in evaluations if e["success_rate"] >= config.success_threshold]
    first = int(successes[0]["episode"]) if successes else None
    reliable = reliable_episode(evaluations, config.success_threshold, config.reliable_window)
    final = evaluations[-1]["success_rate"] if evaluations else 0.0
    elapsed, steps = session.elapsed, agent.num_timesteps - session.steps_before
    summary = {
        "name": config.name,
        "seed": config.seed,
        "episodes": config.episodes,
        "extra_episodes": config.extra_episodes,
        "selection_target": config.selection_target,
        "episodes_trained": agent.num_episodes,
        "first_success_episode": first,
        "reliable_success_episode": reliable,
        "final_success_rate": final,
        "env_steps": agent.num_timesteps,
        "wall_seconds_this_session": round(elapsed, 2),
        "env_steps_per_second": round(steps / max(elapsed, 1e-9), 1),
    }
    if selector is not None:
        kept = selector.best_row
        summary["selected_episode"] = selector.best_episode
        summary["selected_selection_success_rate"] = kept.get("selection_success_rate")
        # what training on past the budget waits for: success_threshold and selection_target,
        # stated beside the kept policy's own measured rates so the verdict can be checked
        summary["targets"] = {
            "success_threshold": config.success_threshold,
            "selection_target": config.selection_target,
        }
        summary["selected_success_rate"] = kept.get("success_rate")
        summary["selected_meets_targets"] = bool(kept) and selector.robust()
        if config.verification_starts and kept:
            summary["selected_robust_starts"] = int(kept["robust_starts"])
            summary["selected_robust_success_rate"] = kept["robust_success_rate"]
    write_text_atomic(run_dir / SUMMARY, json.dumps(summary, indent=2) + "\n")
    return TrainResult(run_dir, agent, first, reliable, final)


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
    summary = run_dir / SUMMARY
    if summary.exists():
        saved = read_summary(summary)
        done = saved["episodes"]
        if done > config.episodes:
            raise RunDirectoryError(
                f"{run_dir} was trained for {done} episodes, more than the {config.episodes} "
                "asked for; use another --out"
            )
        extension = [saved.get(k) for k in BUDGET_KEYS[1:]]
        same = extension == [getattr(config, k) for k in BUDGET_KEYS[1:]]
        if done == config.episodes and same and (run_dir / POLICY).exists():
            return run_dir
    resume = (run_dir / CHECKPOINT).exists()
    return train(config, run_dir, resume=resume, progress=progress).run_dir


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
