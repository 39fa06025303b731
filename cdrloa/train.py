"""Training runs: the DQN on VesselAvoid-v0 with metrics, evaluations, checkpoints and resume.

A run directory holds
- ``config.toml``: the resolved configuration (every agent and env setting spelled out);
- ``metrics.csv``: one row per training episode; ``evaluations.csv``: one row per greedy
  evaluation; ``tb/``: TensorBoard event files;
- ``checkpoint.pt``: the full training state after the last completed checkpoint interval,
  written atomically; ``policy.pt``: the final policy; ``summary.json``.

``resume=True`` continues from ``checkpoint.pt``; the CSV rows written after that checkpoint
are dropped and recomputed, so a resumed run ends with exactly the files of an uninterrupted one.
"""

from __future__ import annotations

import csv
import inspect
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from . import ENV_ID
from .agent import DQN, EpisodeStats, configure_torch_threads
from .atomic import write_text_atomic
from .config import TrainConfig, as_toml_data, read_toml, to_toml
from .controllers import RuleBasedController
from .env import VesselAvoidEnv
from .evaluation import evaluate
from .reward import TERMS

METRIC_FIELDS = (
    "episode", "return", "steps", "reached", "collided", "final_distance", "path_length",
    "epsilon", "mean_loss", *(f"term_{t}" for t in TERMS),
)  # fmt: skip
EVAL_FIELDS = (
    "episode", "success_rate", "reached_rate", "collided_rate", "mean_return",
    "mean_final_distance", "mean_path_length", "mean_terminal_speed", "mean_drift_fraction",
)  # fmt: skip


class EpisodeRecorder(gym.Wrapper):
    """Accumulates what the metrics need over each episode (the agent only sees the last step)."""

    def reset(self, **kwargs):
        self.reached = self.collided = False
        self.terms = dict.fromkeys(TERMS, 0.0)
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.reached |= info["reached"]
        self.collided |= info["collided"]
        for k, v in info["reward_terms"].items():
            self.terms[k] += v
        self.last_info = info
        return obs, reward, terminated, truncated, info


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


def check_same_run(run_dir: Path, config: TrainConfig, context: str, hint: str = "") -> None:
    """Raise unless ``run_dir/config.toml`` is ``config`` up to the episode budget (a continued
    run may be longer; every other setting must be the one it started with). Both sides are
    compared as TOML, as the file was written."""
    saved_path = Path(run_dir) / "config.toml"
    if not saved_path.exists():
        return
    saved, wanted = read_toml(saved_path), as_toml_data(resolved(config))
    changed = [
        f"{key}: {old!r} there, {new!r} here"
        for key, old, new in _differences(saved, wanted)
        if key != "episodes"
    ]
    if changed:
        raise ValueError(
            f"{context}: {saved_path} was written by a run with other settings ("
            + "; ".join(changed)
            + "). "
            + (hint or f"Use another --out, or continue that run with --config {saved_path}")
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


def make_env(config: TrainConfig) -> gym.Env:
    return gym.make(ENV_ID, **config.env)


def reliable_episode(evaluations: list[dict], threshold: float, window: int) -> int | None:
    """Episode of the first evaluation that succeeds and is followed by window - 1 more."""
    ok = [e["success_rate"] >= threshold for e in evaluations]
    for i in range(len(ok) - window + 1):
        if all(ok[i : i + window]):
            return int(evaluations[i]["episode"])
    return None


def _read_rows(path: Path, upto_episode: int) -> list[dict]:
    if not path.exists():
        return []
    with path.open() as f:
        return [row for row in csv.DictReader(f) if int(row["episode"]) <= upto_episode]


class _CsvLog:
    def __init__(self, path: Path, fields: tuple[str, ...], keep: list[dict]):
        self.path, self.fields = path, fields
        # rewrite with only the rows that the checkpoint covers, then append
        with path.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=fields)
            writer.writeheader()
            writer.writerows(keep)
        self.file = path.open("a", newline="")
        self.writer = csv.DictWriter(self.file, fieldnames=fields)

    def write(self, row: dict) -> None:
        self.writer.writerow(row)
        self.file.flush()

    def close(self) -> None:
        self.file.close()


def train(
    config: TrainConfig, run_dir: str | Path, *, resume: bool = False, progress: bool = True
) -> TrainResult:
    configure_torch_threads()
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    checkpoint = run_dir / "checkpoint.pt"
    config = resolved(config)
    config_text = to_toml(config)
    if resume:
        if not checkpoint.exists():
            raise FileNotFoundError(f"--resume: no checkpoint at {checkpoint}")
        check_same_run(run_dir, config, "--resume")
        agent = DQN.load_checkpoint(checkpoint)
        if agent.num_episodes > config.episodes:  # before config.toml is rewritten
            raise ValueError(
                f"--resume: the checkpoint already holds {agent.num_episodes} episodes, more "
                f"than the {config.episodes} asked for"
            )
    elif checkpoint.exists():
        raise FileExistsError(f"{run_dir} already holds a run; use --resume or another --out")
    write_text_atomic(run_dir / "config.toml", config_text)

    env, eval_env = EpisodeRecorder(make_env(config)), make_env(config)
    if not resume:
        agent = DQN.from_env(env, config.dqn_config(), obs_scale=env.unwrapped.observation_scale)
    guide = RuleBasedController(env).predict if config.guide == "rule_based" else None
    done = agent.num_episodes
    kept = _read_rows(run_dir / "metrics.csv", done)
    metrics = _CsvLog(run_dir / "metrics.csv", METRIC_FIELDS, kept)
    evaluations = _read_rows(run_dir / "evaluations.csv", done)
    eval_log = _CsvLog(run_dir / "evaluations.csv", EVAL_FIELDS, evaluations)
    evaluations = [{k: float(v) for k, v in e.items()} for e in evaluations]
    writer = _tensorboard(run_dir / "tb", purge_step=done)
    bar = _progress(config.episodes, done, progress)
    start = time.perf_counter()
    steps_before = agent.num_timesteps

    def on_episode(stats: EpisodeStats) -> None:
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
            eval_log.write(ev)
            evaluations.append(ev)
            _scalars(writer, "eval", ev, episode)
        if episode % config.checkpoint_every == 0 or episode == config.episodes:
            agent.save_checkpoint(checkpoint)
        bar.update(1)
        bar.set_postfix(
            ret=f"{stats.episode_return:.0f}", eps=f"{stats.epsilon:.2f}",
            success=f"{evaluations[-1]['success_rate']:.2f}" if evaluations else "-",
        )  # fmt: skip

    try:
        agent.learn(env, config.episodes - done, callback=on_episode, guide=guide)
    finally:
        bar.close()
        metrics.close()
        eval_log.close()
        writer.close()
        env.close()
        eval_env.close()
    elapsed = time.perf_counter() - start
    agent.save(run_dir / "policy.pt")

    successes = [e for e in evaluations if e["success_rate"] >= config.success_threshold]
    first = int(successes[0]["episode"]) if successes else None
    reliable = reliable_episode(evaluations, config.success_threshold, config.reliable_window)
    final = evaluations[-1]["success_rate"] if evaluations else 0.0
    summary = {
        "name": config.name, "seed": config.seed, "episodes": config.episodes,
        "first_success_episode": first, "reliable_success_episode": reliable,
        "final_success_rate": final, "env_steps": agent.num_timesteps,
        "wall_seconds_this_session": round(elapsed, 2),
        "env_steps_per_second": round((agent.num_timesteps - steps_before) / max(elapsed, 1e-9), 1),
    }  # fmt: skip
    write_text_atomic(run_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
    return TrainResult(run_dir, agent, first, reliable, final)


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
        done = json.loads(summary.read_text())["episodes"]
        if done > config.episodes:
            raise ValueError(
                f"{run_dir} was trained for {done} episodes, more than the {config.episodes} "
                "asked for; use another --out"
            )
        if done == config.episodes and (run_dir / "policy.pt").exists():
            return run_dir
    resume = (run_dir / "checkpoint.pt").exists()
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
