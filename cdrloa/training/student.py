"""Training by the teacher-student method (``method = "distill"``) into a run directory.

``train_student(config, run_dir)`` runs DAgger from the privileged teacher for
``[distill].iterations`` (``cdrloa.training.distill``), then ``[finetune].updates`` PPO
updates (``cdrloa.training.finetune``), and keeps the best policy of its evaluations. The
directory has the format of every run (``cdrloa.training.rundir``), so ``cdrloa export`` and
``cdrloa validate --run`` take it as they take a DQN run:

- ``config.toml`` (resolved), ``metrics.csv`` (one row per training episode, both stages),
  ``evaluations.csv`` (one row per evaluation: after every DAgger iteration and every
  ``eval_every`` updates, the greedy student on ``eval_seeds`` under each ``eval_conditions``
  entry, per condition and over all), ``policy.pt`` (the best evaluation's student: success
  over all the evaluation episodes first, fewer collisions second, the earlier on a tie),
  ``last_policy.pt``, ``summary.json``;
- ``checkpoint.pt`` after every DAgger iteration and evaluation, and ``dagger/iteration-NNN.npz``
  (the states each iteration labelled, written once, hashed in the checkpoint): ``--resume``
  continues from the last checkpoint to the files of an uninterrupted run. Every random draw
  is seeded from the run's seed and the round (episode reset seeds ``seed + episode``, the
  teacher-share draws and the minibatch orders per round), so nothing but the networks, the
  optimisers and the counters needs restoring.

The policy files hold the student as a DQN policy (``DQN.save``): the network's outputs are
logits of the teacher's preference, refined by PPO, and the greedy action is their argmax, as
for a Q-network.
"""

from __future__ import annotations

import hashlib
import io
import json
import time
from contextlib import ExitStack, closing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..agent import DQN
from ..agent.network import QNetwork
from ..util.atomic import (
    remove_stale_temp_files,
    write_bytes_atomic,
    write_text_atomic,
)
from ..util.threads import configure_torch_threads
from . import distill, finetune
from .config import ConfigError, TrainConfig, resolved, to_toml
from .lanes import EnvLanes, Episode
from .rundir import (
    CHECKPOINT,
    CONFIG,
    EVALUATIONS,
    LAST_POLICY,
    METRICS,
    POLICY,
    SUMMARY,
    CsvLog,
    RunDirectoryError,
    check_same_run,
    check_settings,
    lock_run_dir,
    read_history,
)

CHECKPOINT_FORMAT = "cdrloa.student-checkpoint/1"
DATA_DIR = "dagger"
DISTILL, FINETUNE = 0, 1  # the stage column of the logs
# the torch generators of each round draw from seed streams of their own
_FIT_TAG, _PPO_TAG, _SHARE_TAG = 0xF17, 0x990, 0x5A4E


def metric_fields() -> tuple[str, ...]:
    return (
        "episode",
        "stage",
        "round",
        "return",
        "steps",
        "reached",
        "collided",
        "actuation_delay",
        "sensor_latency",
        "disturbance_gain",
        "teacher_share",
    )


def eval_fields(config: TrainConfig) -> tuple[str, ...]:
    per_condition = []
    for i in range(len(_conditions(config))):
        per_condition += [f"success_c{i}", f"collided_c{i}"]
    rates = ("success_rate", "collided_rate", "timeout_rate")
    return ("episode", "stage", "round", *rates, *per_condition)


def _conditions(config: TrainConfig) -> list[tuple[float, float, float]]:
    """(delay, latency, gain) of each evaluation condition; the env's defaults if none."""
    if config.eval_conditions:
        return [tuple(float(v) for v in c) for c in config.eval_conditions]
    env = config.env
    gain = env.get("disturbance", 0.0)
    gain = 1.0 if gain is True else 0.0 if gain is False else gain
    delay, latency = env.get("actuation_delay", 0.0), env.get("sensor_latency", 0.0)
    return [(_low(delay), _low(latency), _low(gain))]


def _low(value) -> float:
    return float(value[0] if isinstance(value, list | tuple) else value)


@dataclass
class StudentResult:
    run_dir: Path
    episodes: int
    selected_success_rate: float
    selected_meets_targets: bool


def train_student(
    config: TrainConfig, run_dir: str | Path, *, resume: bool = False, progress: bool = True
) -> StudentResult:
    """Train ``config`` (method "distill") into ``run_dir``, holding its lock."""
    configure_torch_threads()
    run_dir = Path(run_dir)
    with lock_run_dir(run_dir):
        remove_stale_temp_files(run_dir)
        config = resolved(config)
        with ExitStack() as stack:
            run = _StudentRun(config, run_dir, stack)
            state = run.resumed() if resume else run.fresh()
            run.open(state, progress)
            run.train()
            return run.finish()


class _StudentRun:
    def __init__(self, config: TrainConfig, run_dir: Path, stack: ExitStack):
        self.config, self.run_dir, self.stack = config, run_dir, stack
        self.distill, self.tune = config.distill_settings(), config.finetune_settings()
        self.config_text = to_toml(config)
        self.conditions = _conditions(config)

    # --- start: fresh or resumed ------------------------------------------------------------

    def fresh(self) -> dict[str, Any] | None:
        if (self.run_dir / CHECKPOINT).exists():
            raise FileExistsError(
                f"{self.run_dir} already holds a run; use --resume or another --out"
            )
        return None

    def resumed(self) -> dict[str, Any]:
        path = self.run_dir / CHECKPOINT
        if not path.exists():
            raise FileNotFoundError(f"--resume: no checkpoint at {path}")
        check_same_run(self.run_dir, self.config, "--resume")
        try:
            state = torch.load(path, map_location="cpu", weights_only=False)
        except Exception as exc:  # torch.load raises many types for a damaged file
            raise RunDirectoryError(f"{path}: not a readable checkpoint ({exc})") from None
        if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
            raise RunDirectoryError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint")
        import tomllib

        hint = "Use another --out, or resume it with the settings it was trained with"
        check_settings(tomllib.loads(state["run_config"]), path, self.config, "--resume", hint)
        return state

    def open(self, state: dict[str, Any] | None, progress: bool) -> None:
        config, run_dir, stack = self.config, self.run_dir, self.stack
        self.lanes = stack.enter_context(closing(EnvLanes(config.env, self.distill.lanes)))
        self.eval_lanes = stack.enter_context(
            closing(EnvLanes(config.env, min(self.tune.lanes, self._eval_episodes())))
        )
        self.tune_lanes = stack.enter_context(closing(EnvLanes(config.env, self.tune.lanes)))
        self.teachers = distill.make_teachers(self.lanes, self.distill)
        env = self.lanes.envs[0].unwrapped
        self.obs_shape, self.scale = env.observation_space.shape, env.observation_scale
        self.mirror = getattr(env, "observation_mirror", None)
        self.n_actions = int(env.action_space.n)
        self.student = self._network(self.n_actions)
        self.value = self._value_network()
        self.anchor: QNetwork | None = None
        self.student_optimizer = torch.optim.Adam(self.student.parameters(), lr=self.distill.lr)
        self.value_optimizer = torch.optim.Adam(self.value.parameters(), lr=self.tune.value_lr)
        self.policy_optimizer = torch.optim.Adam(self.student.parameters(), lr=self.tune.lr)
        self.iteration = self.update = self.episodes = 0
        self.data: list[distill.Labelled] = []
        self.data_files: list[tuple[str, str]] = []
        self.evaluations: list[dict[str, float]] = []
        self.best: dict[str, Any] | None = None
        self.start_digest = ""
        if state is not None:
            self._restore(state)
        elif self.tune.start_from:
            self._load_start(Path(self.tune.start_from))
        metrics_prefix, eval_prefix = self._history(state is not None)
        write_text_atomic(run_dir / CONFIG, self.config_text)
        self.metrics = CsvLog(run_dir / METRICS, metric_fields(), metrics_prefix)
        stack.callback(self.metrics.close)
        self.eval_log = CsvLog(run_dir / EVALUATIONS, eval_fields(config), eval_prefix)
        stack.callback(self.eval_log.close)
        from tqdm import tqdm

        total = self.distill.iterations + self.tune.updates + bool(self.tune.start_from)
        done = self.iteration + self.update
        self.bar = tqdm(total=total, initial=done, disable=not progress, unit="round")
        stack.callback(self.bar.close)
        self.started, self.episodes_before = time.perf_counter(), self.episodes

    def _load_start(self, path: Path) -> None:
        """The student from the policy file ``start_from``, refused unless it is this run's
        network on this run's observation (same shape, normalisation and actions)."""
        name = f"finetune.start_from = {str(path)!r}"
        try:
            data = path.read_bytes()
            policy = DQN.load(path).q_net.state_dict()
        except FileNotFoundError:
            raise ConfigError(f"{name}: no such file") from None
        except (OSError, ValueError) as exc:
            raise ConfigError(f"{name}: {exc}") from None
        mine = self.student.state_dict()
        shapes = {k: tuple(v.shape) for k, v in mine.items()}
        if {k: tuple(v.shape) for k, v in policy.items()} != shapes:
            raise ConfigError(
                f"{name}: its network is not this run's [agent] network on this run's "
                f"observation {tuple(self.obs_shape)} and {self.n_actions} actions"
            )
        for buffer in ("obs_scale", "obs_offset"):
            if not torch.equal(policy[buffer], mine[buffer]):
                raise ConfigError(f"{name}: its {buffer} is not this run's observation's")
        self.student.load_state_dict(policy)
        self.start_digest = hashlib.sha256(data).hexdigest()

    def _value_network(self) -> QNetwork:
        if not self.tune.privileged_value:
            return self._network(1, dueling=False)
        frames, features = self.obs_shape
        told = (frames, features + len(finetune.PRIVILEGED))
        scale = finetune.privileged_scale(self.scale)
        return self._network(1, dueling=False, shape=told, scale=scale)

    def _network(
        self, outputs: int, dueling: bool | None = None, shape=None, scale=None
    ) -> QNetwork:
        agent = self.config.dqn_config()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.config.seed + outputs)
            return QNetwork(
                self.obs_shape if shape is None else shape,
                outputs,
                obs_scale=self.scale if scale is None else scale,
                conv_channels=agent.conv_channels,
                kernel_sizes=agent.kernel_sizes,
                hidden=agent.hidden,
                dueling=agent.dueling if dueling is None else dueling,
                # the policy is symmetric; the value network has one output, nothing to mirror
                mirror=self.mirror if agent.mirror_symmetric and outputs > 1 else None,
            )

    def _eval_episodes(self) -> int:
        return len(self.config.eval_seeds) * len(self.conditions)

    def _history(self, resumed: bool) -> tuple[bytes, bytes]:
        claim = f"{self.run_dir / CHECKPOINT} holds {self.episodes} episodes"
        metrics, _ = read_history(
            self.run_dir / METRICS,
            metric_fields(),
            list(range(1, self.episodes + 1)),
            claim,
            required=resumed,
        )
        expected = [int(e["episode"]) for e in self.evaluations]
        evaluations, rows = read_history(
            self.run_dir / EVALUATIONS, eval_fields(self.config), expected, claim, required=resumed
        )
        self.evaluations = rows
        return metrics, evaluations

    # --- the stages -------------------------------------------------------------------------

    def train(self) -> None:
        while self.iteration < self.distill.iterations:
            self._dagger_round()
        if self.anchor is None:  # the distilled (or given) policy, which fine-tuning stays near
            self.anchor = _frozen_copy(self.student, self._network(self.n_actions))
        if self.tune.start_from and not self.evaluations:  # the given policy may stay the best
            self._evaluate(FINETUNE, 0)
            self._advance()
        while self.update < self.tune.updates:
            self._ppo_round()

    def _seeds(self, n: int) -> list[int]:
        return [self.config.seed + self.episodes + i for i in range(n)]

    def _dagger_round(self) -> None:
        i, s = self.iteration, self.distill
        share = s.share(i)
        rng = np.random.default_rng([self.config.seed, _SHARE_TAG, i])
        episodes, labelled = distill.rollouts(
            self.lanes, self.teachers, self.student, self._seeds(s.rollouts(i)), share, rng
        )
        self._save_data(i, labelled)
        generator = torch.Generator().manual_seed(_round_seed(self.config.seed, _FIT_TAG, i))
        distill.fit(self.student, self.student_optimizer, self.data, s, generator)
        self._log_episodes(episodes, DISTILL, i, share)
        self.iteration += 1
        self._evaluate(DISTILL, self.iteration)
        self._advance()

    def _ppo_round(self) -> None:
        u, s = self.update, self.tune
        generator = torch.Generator().manual_seed(_round_seed(self.config.seed, _PPO_TAG, u))
        episodes, log_probs = finetune.rollouts(
            self.tune_lanes, self.student, self._seeds(s.lanes), generator
        )
        batch = finetune.advantages(episodes, log_probs, self.value, s)
        learners = finetune.Learners(
            self.student, self.value, self.anchor, self.policy_optimizer, self.value_optimizer
        )
        finetune.update(learners, batch, s, generator, train_policy=u >= s.value_warmup)
        self._log_episodes(episodes, FINETUNE, u, 0.0)
        self.update += 1
        if self.update % s.eval_every == 0 or self.update == s.updates:
            self._evaluate(FINETUNE, self.update)
            self._advance()
        else:
            self.bar.update(1)

    def _advance(self) -> None:
        self._checkpoint()
        self.bar.update(1)
        last = self.evaluations[-1]
        self.bar.set_postfix(success=f"{last['success_rate']:.3f}", kept=self._kept_rate())

    def _kept_rate(self) -> str:
        return "-" if self.best is None else f"{self.best['score'][0]:.3f}"

    # --- evaluation and selection -----------------------------------------------------------

    def _evaluate(self, stage: int, round_: int) -> None:
        plan = [
            (seed, {"actuation_delay": d, "sensor_latency": lat, "disturbance": g})
            for d, lat, g in self.conditions
            for seed in self.config.eval_seeds
        ]
        episodes = self.eval_lanes.run_all(
            [seed for seed, _ in plan],
            lambda obs, _: distill.greedy(self.student, obs),
            [options for _, options in plan],
        )
        row: dict[str, float] = {"episode": self.episodes, "stage": stage, "round": round_}
        outcomes = [e.outcome for e in episodes]
        row.update(_rates(outcomes))
        per = len(self.config.eval_seeds)
        for c in range(len(self.conditions)):
            rates = _rates(outcomes[c * per : (c + 1) * per])
            row[f"success_c{c}"] = rates["success_rate"]
            row[f"collided_c{c}"] = rates["collided_rate"]
        self.eval_log.write(row)
        self.evaluations.append(row)
        score = (row["success_rate"], -row["collided_rate"])
        if self.best is None or score > tuple(self.best["score"]):
            index = len(self.evaluations) - 1
            self.best = {"score": score, "index": index, "state": _state_bytes(self.student)}

    # --- files ------------------------------------------------------------------------------

    def _log_episodes(self, episodes: list[Episode], stage: int, round_: int, share: float):
        for e in episodes:
            self.episodes += 1
            self.metrics.write(
                {
                    "episode": self.episodes,
                    "stage": stage,
                    "round": round_,
                    "return": float(np.sum(e.rewards)),
                    "steps": e.steps,
                    "reached": int(e.reached),
                    "collided": int(e.collided),
                    "actuation_delay": e.info["actuation_delay"],
                    "sensor_latency": e.info["sensor_latency"],
                    "disturbance_gain": e.info["disturbance_gain"],
                    "teacher_share": share,
                }
            )

    def _save_data(self, iteration: int, labelled: distill.Labelled) -> None:
        buffer = io.BytesIO()
        np.savez(buffer, observations=labelled.observations, scores=labelled.scores)
        data = buffer.getvalue()
        name = f"{DATA_DIR}/iteration-{iteration:03d}.npz"
        (self.run_dir / DATA_DIR).mkdir(exist_ok=True)
        write_bytes_atomic(self.run_dir / name, data)
        self.data.append(labelled)
        self.data_files.append((name, hashlib.sha256(data).hexdigest()))

    def _checkpoint(self) -> None:
        self.metrics.sync()
        self.eval_log.sync()
        state = {
            "format": CHECKPOINT_FORMAT,
            "run_config": self.config_text,
            "iteration": self.iteration,
            "update": self.update,
            "episodes": self.episodes,
            "evaluations": [int(e["episode"]) for e in self.evaluations],
            "student": self.student.state_dict(),
            "student_optimizer": self.student_optimizer.state_dict(),
            "policy_optimizer": self.policy_optimizer.state_dict(),
            "value": self.value.state_dict(),
            "value_optimizer": self.value_optimizer.state_dict(),
            "anchor": None if self.anchor is None else self.anchor.state_dict(),
            "best": self.best,
            "data": self.data_files,
            "start_from_sha256": self.start_digest,
        }
        buffer = io.BytesIO()
        torch.save(state, buffer)
        write_bytes_atomic(self.run_dir / CHECKPOINT, buffer.getvalue())

    def _restore(self, state: dict[str, Any]) -> None:
        path = self.run_dir / CHECKPOINT
        try:
            self.iteration, self.update = int(state["iteration"]), int(state["update"])
            self.episodes = int(state["episodes"])
            self.evaluations = [{"episode": e} for e in state["evaluations"]]
            self.student.load_state_dict(state["student"])
            self.student_optimizer.load_state_dict(state["student_optimizer"])
            self.policy_optimizer.load_state_dict(state["policy_optimizer"])
            self.value.load_state_dict(state["value"])
            self.value_optimizer.load_state_dict(state["value_optimizer"])
            if state["anchor"] is not None:
                self.anchor = self._network(self.n_actions)
                self.anchor.load_state_dict(state["anchor"])
                self.anchor.requires_grad_(False)
            self.best = state["best"]
            self.start_digest = state.get("start_from_sha256", "")
            files = [tuple(f) for f in state["data"]]
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise RunDirectoryError(f"{path}: a damaged checkpoint ({exc})") from None
        for name, digest in files:
            data = (self.run_dir / name).read_bytes() if (self.run_dir / name).exists() else b""
            if hashlib.sha256(data).hexdigest() != digest:
                raise RunDirectoryError(
                    f"{self.run_dir / name} is missing or not the file {path} was written with; "
                    "restore it, or start the run again in another --out"
                )
            with np.load(io.BytesIO(data)) as arrays:
                self.data.append(distill.Labelled(arrays["observations"], arrays["scores"]))
        self.data_files = files

    def finish(self) -> StudentResult:
        """The policies, then ``summary.json`` (written last)."""
        self._save_policy(self.run_dir / LAST_POLICY, _state_bytes(self.student))
        self._save_policy(self.run_dir / POLICY, self.best["state"])
        kept = self.evaluations[self.best["index"]]
        threshold = self.config.success_threshold
        meets = all(kept[f"success_c{c}"] >= threshold for c in range(len(self.conditions)))
        elapsed = time.perf_counter() - self.started
        summary = {
            "name": self.config.name,
            "seed": self.config.seed,
            "method": "distill",
            "episodes": self.episodes,
            "episodes_trained": self.episodes,
            "dagger_iterations": self.iteration,
            "ppo_updates": self.update,
            "labelled_states": int(sum(len(d) for d in self.data)),
            **(
                {"start_from": self.tune.start_from, "start_from_sha256": self.start_digest}
                if self.tune.start_from
                else {}
            ),
            "selected_evaluation": {k: kept[k] for k in ("episode", "stage", "round")},
            "selected_success_rate": kept["success_rate"],
            "selected_collided_rate": kept["collided_rate"],
            "selected_success_by_condition": {
                _condition_name(c): kept[f"success_c{i}"] for i, c in enumerate(self.conditions)
            },
            "success_threshold": threshold,
            # every evaluation condition's success at or above success_threshold
            "selected_meets_targets": meets,
            "wall_seconds_this_session": round(elapsed, 2),
            "episodes_this_session": self.episodes - self.episodes_before,
        }
        write_text_atomic(self.run_dir / SUMMARY, json.dumps(summary, indent=2) + "\n")
        return StudentResult(self.run_dir, self.episodes, kept["success_rate"], meets)

    def _save_policy(self, path: Path, state: bytes) -> None:
        """The student as a DQN policy file (network, normalisation, spaces, config)."""
        env = self.lanes.envs[0]
        agent = DQN.from_env(env, self.config.dqn_config())
        agent.q_net.load_state_dict(torch.load(io.BytesIO(state), weights_only=True))
        agent.save(path)


def _rates(outcomes: list[str]) -> dict[str, float]:
    n = max(1, len(outcomes))
    return {
        "success_rate": outcomes.count("success") / n,
        "collided_rate": outcomes.count("collision") / n,
        "timeout_rate": outcomes.count("timeout") / n,
    }


def _condition_name(condition: tuple[float, float, float]) -> str:
    delay, latency, gain = condition
    return f"delay {delay:g} s, latency {latency:g} s, gain {gain:g}"


def _state_bytes(net: torch.nn.Module) -> bytes:
    buffer = io.BytesIO()
    torch.save(net.state_dict(), buffer)
    return buffer.getvalue()


def _frozen_copy(net: QNetwork, into: QNetwork) -> QNetwork:
    into.load_state_dict(net.state_dict())
    return into.requires_grad_(False)


def _round_seed(seed: int, tag: int, round_: int) -> int:
    return int(np.random.SeedSequence([seed, tag, round_]).generate_state(1, np.uint64)[0] >> 1)
