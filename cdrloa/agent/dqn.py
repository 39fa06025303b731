"""DQN for CDRLOA (paper Algorithm 1), readable top to bottom, with an SB3-like surface.

Algorithm 1 in code: for every episode, for every control step, pick an epsilon-greedy action from
the Q-network over the stacked observation X_CNN(t), step the environment, store the transition in
the replay D_e, sample a minibatch, regress Q(X_CNN(j), tau_j) on the target y_j and copy the
network into the target network every C = 50 updates. On top of the paper (all switchable in
``DQNConfig``): Double DQN targets, a dueling head, n-step returns, Huber loss, gradient clipping,
and time-limit truncation kept apart from termination (the episode length T_c = 50 is a time limit,
so its last transition is bootstrapped, not treated as terminal).

Reproducibility: the network is initialised from ``seed`` under a forked torch RNG, exploration and
replay sampling use their own numpy Generators, and episode ``e`` starts with
``env.reset(seed=seed + e)``. A checkpoint taken between episodes therefore resumes bit-identically
(at a fixed torch thread count, see ``configure_torch_threads``).
"""

from __future__ import annotations

import copy
import math
import random
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F

from ..env.mirror import ObservationMirror
from .adam import FlatAdam
from .config import DQNConfig
from .flat import FlatParameters
from .network import QNetwork
from .novelty import VisitCounts
from .prioritized import PrioritizedReplayBuffer
from .replay import ReplayBuffer, ReplaySample
from .runtime import atomic_torch_save

Guide = Callable[[np.ndarray], int]  # a prior policy (e.g. a rule-based controller)

POLICY_FORMAT = "cdrloa.dqn.policy/1"
CHECKPOINT_FORMAT = "cdrloa.dqn.checkpoint/2"  # /2: FlatAdam state instead of torch.optim.Adam


class CheckpointError(ValueError):
    """A policy or checkpoint file cannot be used (unreadable, damaged, not a cdrloa file, or
    missing part of its state); the message names the path and what is wrong."""


@dataclass
class EpisodeStats:
    """Passed to the ``learn`` callback after every episode."""

    episode: int  # index e of the episode (its reset seed is config.seed + e)
    episode_return: float  # undiscounted sum of rewards
    length: int
    epsilon: float  # exploration rate at the episode's last step
    mean_loss: float  # NaN if no update happened in this episode
    terminated: bool
    truncated: bool
    total_timesteps: int
    info: dict[str, Any] = field(default_factory=dict)  # last info of the episode


def td_target(
    rewards: torch.Tensor,
    discounts: torch.Tensor,
    next_q_target: torch.Tensor,
    next_q_online: torch.Tensor | None = None,
) -> torch.Tensor:
    """y = R + discount * Q_target(s', a*), paper eq. 34 / Algorithm 1 line 22, generalised.

    ``rewards`` (B,) are n-step returns and ``discounts`` (B,) are ``gamma**k`` (0 after a
    termination), so n-step targets need nothing else. ``next_q_*`` are (B, n_actions) at the
    bootstrap observation. Plain DQN: ``a* = argmax Q_target``. Double DQN (pass
    ``next_q_online``): ``a* = argmax Q_online``, evaluated by the target network.
    """
    if next_q_online is None:
        next_v = next_q_target.max(dim=1).values
    else:
        a_star = next_q_online.argmax(dim=1, keepdim=True)
        next_v = next_q_target.gather(1, a_star).squeeze(1)
    return rewards + discounts * next_v


class DQN:
    """Deep Q-learning agent: ``learn`` / ``predict`` / ``save`` / ``load`` like Stable-Baselines3.

    ``obs_scale`` / ``obs_offset`` (per feature or per element) become buffers of the Q-network,
    so normalisation travels with saved policies and ONNX exports.

    The networks' parameters live in one flat tensor each (``cdrloa.agent.flat``) and
    ``self.optimizer`` is a ``FlatAdam`` on it, not a ``torch.optim`` optimiser: it has no
    ``param_groups`` for torch LR schedulers (set ``optimizer.lr``), and ``q_net`` parameters'
    ``.grad`` stay ``None`` (the gradient is ``self._online.flat.grad``). A deep copy of the
    agent is refused at its next update; copy the training state with ``save_checkpoint`` /
    ``load_checkpoint`` (which also restores the process's global RNGs) or the policy with
    ``save`` / ``load``.
    """

    def __init__(
        self,
        observation_space: gym.spaces.Box,
        action_space: gym.spaces.Discrete,
        config: DQNConfig | None = None,
        *,
        obs_scale=None,
        obs_offset=None,
        mirror: ObservationMirror | None = None,
    ) -> None:
        if not isinstance(observation_space, gym.spaces.Box):
            raise TypeError(f"observation_space must be a Box, got {observation_space!r}")
        if not isinstance(action_space, gym.spaces.Discrete):
            raise TypeError(f"action_space must be Discrete, got {action_space!r}")
        self.config = cfg = config if config is not None else DQNConfig()
        self.observation_space = observation_space
        self.action_space = action_space
        self.obs_shape = tuple(observation_space.shape)
        self.n_actions = int(action_space.n)
        self._action_start = int(action_space.start)
        if cfg.torch_deterministic:
            # Process-wide, but free here: the CPU kernels this agent uses are deterministic;
            # it turns any future nondeterministic op into a warning instead of silent drift.
            torch.use_deterministic_algorithms(True, warn_only=True)

        # Fork the torch RNG so building an agent neither depends on nor disturbs global state.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            layers = dict(
                conv_channels=cfg.conv_channels,
                kernel_sizes=cfg.kernel_sizes,
                hidden=cfg.hidden,
                dueling=cfg.dueling,
                mirror=mirror if cfg.mirror_symmetric else None,
            )
            self.q_net = QNetwork(
                self.obs_shape, self.n_actions, obs_scale=obs_scale, obs_offset=obs_offset, **layers
            )
            self.target_net = QNetwork(self.obs_shape, self.n_actions, **layers)
        self.target_net.load_state_dict(self.q_net.state_dict())  # theta- = theta (line 5)
        self.target_net.requires_grad_(False)
        # the policy: the online network, or the moving average of its weights
        self.average_net = None
        if cfg.policy_average is not None:
            self.average_net = copy.deepcopy(self.q_net).requires_grad_(False)
        self.policy_net = self.average_net if self.average_net is not None else self.q_net
        # One flat tensor per network: Adam, clipping and target updates are single ops.
        self._online = FlatParameters(self.q_net)
        self._target = FlatParameters(self.target_net)
        self._average = FlatParameters(self.average_net) if self.average_net is not None else None
        self.optimizer = FlatAdam(self._online.flat, lr=cfg.lr)
        replay = dict(n_step=cfg.n_step, gamma=cfg.gamma, seed=cfg.seed)
        self.replay = (
            PrioritizedReplayBuffer(
                cfg.buffer_size, self.obs_shape, alpha=cfg.priority_alpha, **replay
            )
            if cfg.prioritized_replay
            else ReplayBuffer(cfg.buffer_size, self.obs_shape, **replay)
        )
        # Separate streams: exploration must not shift when predict() is used for evaluation.
        self.rng = np.random.default_rng([cfg.seed, 1])
        self.predict_rng = np.random.default_rng([cfg.seed, 2])
        self.num_timesteps = 0
        self.num_episodes = 0
        self.num_updates = 0
        self._repeat_action, self._repeat_left = 0, 0  # the running ez-greedy segment
        self.novelty = None
        if cfg.novelty_bonus > 0:
            frame = self.obs_shape[-1]
            if max(cfg.novelty_features) >= frame:
                raise ValueError(
                    f"DQNConfig.novelty_features {cfg.novelty_features} index past the "
                    f"{frame} features of a frame"
                )
            self.novelty = VisitCounts(cfg.novelty_bonus, cfg.novelty_features, cfg.novelty_cell)
        self.mirror = mirror
        sizes = (self.obs_shape[-1], self.n_actions)
        if mirror is not None and (mirror.n_features, mirror.n_actions) != sizes:
            raise ValueError(
                f"mirror maps {mirror.n_features} features and {mirror.n_actions} actions; the "
                f"observations have {self.obs_shape[-1]} per frame and there are "
                f"{self.n_actions} actions"
            )
        for name in ("mirror_augment", "mirror_symmetric"):
            if getattr(cfg, name) and mirror is None:
                raise ValueError(
                    f"DQNConfig.{name} = True needs the observation's mirror map (mirror=, or "
                    "an env with observation_mirror: obs_mode = 'relative')"
                )
        # Act path: one preallocated input tensor sharing memory with a numpy array.
        self._act_np = np.zeros((1, *self.obs_shape), dtype=np.float32)
        self._act_t = torch.from_numpy(self._act_np)

    @classmethod
    def from_env(cls, env: gym.Env, config: DQNConfig | None = None, **kwargs) -> DQN:
        """Like ``DQN(env.observation_space, env.action_space, config)``, taking the env's
        ``observation_scale`` / ``observation_offset`` (if it has them) for normalisation."""
        unwrapped = env.unwrapped
        kwargs.setdefault("obs_scale", getattr(unwrapped, "observation_scale", None))
        kwargs.setdefault("obs_offset", getattr(unwrapped, "observation_offset", None))
        kwargs.setdefault("mirror", getattr(unwrapped, "observation_mirror", None))
        return cls(env.observation_space, env.action_space, config, **kwargs)

    # -- acting ------------------------------------------------------------------------------

    def epsilon(self) -> float:
        cfg = self.config
        t = self.num_timesteps if cfg.eps_decay_unit == "steps" else self.num_episodes
        return _linear(cfg.eps_start, cfg.eps_end, t, cfg.eps_decay)

    def _greedy(self, obs: np.ndarray) -> int:
        np.copyto(self._act_np[0], obs, casting="unsafe")
        with torch.inference_mode():
            return int(self.q_net(self._act_t).argmax(dim=1))

    def _act(self, obs: np.ndarray, epsilon: float, guide: Guide | None = None) -> int:
        # Draw all numbers every step so the RNG stream does not depend on the network.
        explore, guided = (
            self.rng.random() < epsilon,
            self.rng.random() < self.config.guide_fraction,
        )
        random_action = int(self.rng.integers(self.n_actions))
        if self.config.explore_repeat == "zeta":
            return self._act_repeating(obs, explore, random_action, guide if guided else None)
        if not explore:
            return self._greedy(obs)
        return (
            int(guide(obs)) - self._action_start if guide is not None and guided else random_action
        )

    def _act_repeating(
        self, obs: np.ndarray, explore: bool, random_action: int, guide: Guide | None
    ) -> int:
        """ez-greedy: a running exploratory segment continues; otherwise epsilon starts one (a
        guided exploratory action is a segment of one step)."""
        duration = min(int(self.rng.zipf(self.config.repeat_exponent)), self.config.repeat_max)
        if self._repeat_left > 0:
            self._repeat_left -= 1
            return self._repeat_action
        if not explore:
            return self._greedy(obs)
        if guide is not None:
            return int(guide(obs)) - self._action_start
        self._repeat_action, self._repeat_left = random_action, duration - 1
        return random_action

    def predict(self, obs, deterministic: bool = True):
        """Greedy action for one observation (-> int) or a batch (-> np.ndarray of ints).

        ``deterministic=False`` is epsilon-greedy with ``eps_end``, drawn from a generator of its
        own so evaluation does not perturb training."""
        obs = np.asarray(obs, dtype=np.float32)
        single = obs.shape == self.obs_shape
        if not single and obs.shape[1:] != self.obs_shape:
            raise ValueError(
                f"obs has shape {obs.shape}; expected {self.obs_shape} "
                f"or (batch, *{self.obs_shape})"
            )
        batch = obs[None] if single else obs
        with torch.inference_mode():
            actions = self.policy_net(torch.from_numpy(batch)).argmax(dim=1).numpy()
        if not deterministic:
            explore = self.predict_rng.random(len(actions)) < self.config.eps_end
            random_actions = self.predict_rng.integers(self.n_actions, size=len(actions))
            actions = np.where(explore, random_actions, actions)
        actions = actions + self._action_start
        return int(actions[0]) if single else actions.astype(np.int64)

    # -- learning ----------------------------------------------------------------------------

    @property
    def priority_beta(self) -> float:
        """Prioritised replay's importance exponent now: priority_beta rising to 1."""
        cfg = self.config
        return _linear(cfg.priority_beta, 1.0, self.num_timesteps, cfg.priority_beta_steps)

    @property
    def learning_rate(self) -> float:
        """The step size now: lr, or on its way down to lr_end."""
        cfg = self.config
        if cfg.lr_end is None:
            return cfg.lr
        return _linear(cfg.lr, cfg.lr_end, self.num_timesteps, cfg.lr_decay_steps)

    def _train_step(self) -> float:
        cfg = self.config
        self.optimizer.lr = self.learning_rate
        weights = None
        if cfg.prioritized_replay:
            batch, weights = self.replay.sample_weighted(cfg.batch_size, self.priority_beta)
        else:
            batch = self.replay.sample(cfg.batch_size)
        if cfg.mirror_augment:
            batch = self._mirror_half(batch)
        obs = torch.from_numpy(batch.obs)
        next_obs = torch.from_numpy(batch.next_obs)
        actions = torch.from_numpy(batch.actions)
        with torch.no_grad():
            next_q_target = self.target_net(next_obs)
            next_q_online = self.q_net(next_obs) if cfg.double_dqn else None
            y = td_target(
                torch.from_numpy(batch.rewards),
                torch.from_numpy(batch.discounts),
                next_q_target,
                next_q_online,
            )
        q = self.q_net(obs).gather(1, actions.unsqueeze(1)).squeeze(1)
        if weights is None:
            loss = F.smooth_l1_loss(q, y) if cfg.huber else F.mse_loss(q, y)
        else:
            each = F.smooth_l1_loss(q, y, reduction="none") if cfg.huber else (q - y).square()
            loss = (torch.from_numpy(weights) * each).mean()
        self._online.set_grad_from(loss)
        # always called: it also refuses a non-finite gradient before it reaches the weights
        self._online.clip_grad_norm_(math.inf if cfg.max_grad_norm is None else cfg.max_grad_norm)
        self.optimizer.step()
        if weights is not None:  # after the check above: the errors are finite
            self.replay.update_priorities(batch.indices, (y - q).detach().numpy())
        self.num_updates += 1

        if cfg.target_update == "hard":
            if self.num_updates % cfg.target_update_interval == 0:  # line 24, every C updates
                self._target.copy_from(self._online)
        else:
            self._target.lerp_towards(self._online, cfg.tau)
        if self._average is not None:
            self._average.lerp_towards(self._online, cfg.policy_average)
        return loss.item()

    def _mirror_half(self, batch: ReplaySample) -> ReplaySample:
        """The batch with each transition replaced by its mirror image with probability 1/2
        (drawn from the replay's generator, so a resumed run draws the same)."""
        flip = self.replay.rng.random(len(batch.actions)) < 0.5
        mirror = self.mirror
        obs, next_obs, actions = batch.obs.copy(), batch.next_obs.copy(), batch.actions.copy()
        obs[flip] = mirror.observations(obs[flip])
        next_obs[flip] = mirror.observations(next_obs[flip])
        actions[flip] = mirror.actions(actions[flip])
        return batch._replace(obs=obs, next_obs=next_obs, actions=actions)

    def learn(
        self,
        env: gym.Env,
        episodes: int,
        *,
        callback: Callable[[EpisodeStats], bool | None] | None = None,
        guide: Guide | None = None,
        start_episode: int | None = None,
    ) -> DQN:
        """Run ``episodes`` whole episodes of Algorithm 1 on ``env``.

        Episode indices continue from ``start_episode`` (default: the number of episodes this
        agent has already run, so a loaded checkpoint resumes where it stopped). ``callback``
        gets an ``EpisodeStats`` after each episode, once all counters are updated, so it may
        call ``save_checkpoint``; returning ``False`` stops training. ``guide`` supplies
        ``config.guide_fraction`` of the exploratory actions (see ``DQNConfig``).
        """
        if episodes < 0:
            raise ValueError(f"episodes must be >= 0, got {episodes}")
        if tuple(env.observation_space.shape) != self.obs_shape:
            raise ValueError(
                f"env observation_space shape {env.observation_space.shape} != agent's "
                f"{self.obs_shape}"
            )
        if getattr(env.action_space, "n", None) != self.n_actions:
            raise ValueError(f"env action_space {env.action_space} != agent's {self.action_space}")
        cfg = self.config
        first = self.num_episodes if start_episode is None else int(start_episode)
        for episode in range(first, first + episodes):
            obs, info = env.reset(seed=cfg.seed + episode)
            self._repeat_left = 0  # exploratory segments end with the episode (and checkpoint)
            ep_return, length, losses = 0.0, 0, []
            terminated = truncated = False
            while not (terminated or truncated):
                epsilon = self.epsilon()
                action = self._act(obs, epsilon, guide)
                next_obs, reward, terminated, truncated, info = env.step(
                    action + self._action_start
                )
                learned = reward + self.novelty.bonus(next_obs) if self.novelty else reward
                self.replay.add(
                    obs, action, cfg.reward_scale * learned, next_obs, terminated, truncated
                )
                self.num_timesteps += 1
                ep_return += float(reward)
                length += 1
                obs = next_obs
                if (
                    self.num_timesteps >= cfg.learning_starts
                    and self.num_timesteps % cfg.train_freq == 0
                ):
                    for _ in range(cfg.gradient_steps):
                        losses.append(self._train_step())
            self.num_episodes = episode + 1
            stats = EpisodeStats(
                episode=episode,
                episode_return=ep_return,
                length=length,
                epsilon=epsilon,
                mean_loss=float(np.mean(losses)) if losses else math.nan,
                terminated=bool(terminated),
                truncated=bool(truncated),
                total_timesteps=self.num_timesteps,
                info=dict(info),
            )
            if callback is not None and callback(stats) is False:
                break
        return self

    # -- persistence -------------------------------------------------------------------------

    # What a training run stored with the checkpoint this agent was loaded from (the run's
    # resolved config.toml text), None otherwise; see ``save_checkpoint``.
    run_config: str | None = None
    attachments: dict[str, bytes] = {}  # noqa: RUF012 (replaced per agent by load_checkpoint)

    def _policy_state(self) -> dict[str, Any]:
        space = self.observation_space
        return {
            "config": self.config.to_dict(),
            "obs_low": torch.from_numpy(np.array(space.low, dtype=np.float32)),
            "obs_high": torch.from_numpy(np.array(space.high, dtype=np.float32)),
            "n_actions": self.n_actions,
            "action_start": self._action_start,
            # the policy (the averaged network if there is one), incl. the obs_scale /
            # obs_offset buffers
            "q_net": self.policy_net.state_dict(),
            **({"mirror": self.mirror.to_dict()} if self.mirror is not None else {}),
        }

    @classmethod
    def _from_policy_state(cls, state: dict[str, Any]) -> DQN:
        obs_space = gym.spaces.Box(
            state["obs_low"].numpy(), state["obs_high"].numpy(), dtype=np.float32
        )
        action_space = gym.spaces.Discrete(state["n_actions"], start=state["action_start"])
        mirror = state.get("mirror")
        mirror = ObservationMirror.from_dict(mirror) if mirror is not None else None
        agent = cls(obs_space, action_space, DQNConfig.from_dict(state["config"]), mirror=mirror)
        for net in (agent.q_net, agent.target_net, agent.average_net):
            if net is not None:
                net.load_state_dict(state["q_net"])
        return agent

    def save(self, path: str | Path) -> Path:
        """Policy only (network incl. normalisation, config, spaces), written atomically."""
        return atomic_torch_save({"format": POLICY_FORMAT, **self._policy_state()}, path)

    @classmethod
    def load(cls, path: str | Path) -> DQN:
        """Policy from a ``save`` file or from a training checkpoint (its policy part).

        A file that is empty, damaged, truncated, not a cdrloa file or missing part of the
        policy raises ``CheckpointError`` naming it; a missing file raises FileNotFoundError."""
        formats = (POLICY_FORMAT, CHECKPOINT_FORMAT)
        state = _load(path, *formats)
        _require(path, state, _POLICY_KEYS, "policy")
        with _state_errors(path, "policy"):
            return cls._from_policy_state(state)

    def save_checkpoint(
        self,
        path: str | Path,
        *,
        run_config: str | None = None,
        attachments: dict[str, bytes] | None = None,
    ) -> Path:
        """Full training state, written atomically; take it between episodes (e.g. in the
        ``learn`` callback) — an episode in progress is not part of it.

        ``run_config`` (text) is stored with it and comes back as ``run_config`` of the agent
        ``load_checkpoint`` returns: a training run keeps its resolved settings there, so a
        resume can be checked against the settings the checkpoint was trained with.
        ``attachments`` (name -> bytes, e.g. a run's best policy so far) come back as
        ``attachments``: they are part of the same atomic write."""
        replay = self.replay.state_dict()
        for name in self.replay._ARRAYS:
            replay[name] = torch.from_numpy(replay[name])
        state = {
            "format": CHECKPOINT_FORMAT,
            **self._policy_state(),
            "target_net": self.target_net.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            # the network that learns, when the policy ("q_net") is its average
            **({"online_net": self.q_net.state_dict()} if self.average_net is not None else {}),
            "replay": replay,
            "rng": {
                "explore": self.rng.bit_generator.state,
                "predict": self.predict_rng.bit_generator.state,
                "torch": torch.get_rng_state(),
                "python": random.getstate(),
                "numpy_global": _np_global_state(),
            },
            "counters": {
                "num_timesteps": self.num_timesteps,
                "num_episodes": self.num_episodes,
                "num_updates": self.num_updates,
            },
        }
        if self.novelty is not None:
            state["novelty"] = self.novelty.state_dict()
        if run_config is not None:
            state["run_config"] = str(run_config)
        if attachments:
            state["attachments"] = {str(k): bytes(v) for k, v in attachments.items()}
        return atomic_torch_save(state, path)

    @classmethod
    def load_checkpoint(cls, path: str | Path) -> DQN:
        """Restore an agent (and the process's torch/python/numpy global RNGs) from a checkpoint.

        Damaged or incomplete files raise ``CheckpointError`` naming the path, before any global
        RNG is touched."""
        state = _load(path, CHECKPOINT_FORMAT)
        _require(path, state, _CHECKPOINT_KEYS, "checkpoint")
        run_config = state.get("run_config")
        if run_config is not None and not isinstance(run_config, str):
            raise CheckpointError(
                f"{path}: the checkpoint's run_config is a {type(run_config).__name__}, not text"
            )
        with _state_errors(path, "checkpoint"):
            agent = cls._from_policy_state(state)
            if agent.average_net is not None:
                if "online_net" not in state:
                    raise KeyError("online_net (the network whose weights the policy averages)")
                agent.q_net.load_state_dict(state["online_net"])
            agent.target_net.load_state_dict(state["target_net"])
            agent.optimizer.load_state_dict(state["optimizer"])
            replay = dict(state["replay"])
            for name in agent.replay._ARRAYS:
                replay[name] = replay[name].numpy()
            agent.replay.load_state_dict(replay)
            rng = state["rng"]
            explore, predict = rng["explore"], rng["predict"]
            torch_state, python_state = rng["torch"], _to_tuple(rng["python"])
            numpy_state = _to_tuple(rng["numpy_global"])
            counters = {name: int(value) for name, value in state["counters"].items()}
            if set(counters) != {"num_timesteps", "num_episodes", "num_updates"}:
                raise KeyError(f"counters {sorted(counters)}")
            if agent.novelty is not None:
                if "novelty" not in state:
                    raise KeyError("novelty (the visit counts of the exploration bonus)")
                agent.novelty.load_state_dict(state["novelty"])
            agent.rng.bit_generator.state = explore
            agent.predict_rng.bit_generator.state = predict
            # the process-wide RNGs last: a damaged file leaves them as they were
            torch.set_rng_state(torch_state)
            random.setstate(python_state)
            np.random.set_state(numpy_state)  # noqa: NPY002 (others may use it)
        attachments = state.get("attachments", {})
        if not isinstance(attachments, dict) or not all(
            isinstance(v, bytes) for v in attachments.values()
        ):
            raise CheckpointError(f"{path}: the checkpoint's attachments are not name -> bytes")
        for name, value in counters.items():
            setattr(agent, name, value)
        agent.run_config, agent.attachments = run_config, dict(attachments)
        return agent


_POLICY_KEYS = ("config", "obs_low", "obs_high", "n_actions", "action_start", "q_net")
_CHECKPOINT_KEYS = (*_POLICY_KEYS, "target_net", "optimizer", "replay", "rng", "counters")


def _linear(start: float, end: float, t: float, length: float) -> float:
    """A schedule: ``start`` moving linearly to ``end`` over ``length`` (of t), then ``end``
    (at once for a length of 0)."""
    frac = min(1.0, t / length) if length > 0 else 1.0
    return start + frac * (end - start)


def _np_global_state() -> tuple:
    # The agent itself uses Generators; the legacy global state is kept for code that does not.
    name, keys, pos, has_gauss, cached = np.random.get_state()  # noqa: NPY002
    return name, torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, cached


def _to_tuple(x):
    """Nested lists -> tuples and tensors -> numpy (for random.setstate / np.random.set_state)."""
    if isinstance(x, torch.Tensor):
        return x.numpy().astype(np.uint32)
    if isinstance(x, list | tuple):
        return tuple(_to_tuple(v) for v in x)
    return x


def _describe(exc: BaseException, limit: int = 300) -> str:
    """``Type: first line of the message``, shortened (torch's messages run to pages)."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    text = lines[0] if lines else ""
    if len(text) > limit:
        text = text[: limit - 3] + "..."
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _load(path: str | Path, *formats: str) -> dict[str, Any]:
    # weights_only=True: the files hold tensors and plain Python values only, so no pickled code
    # can run on load.
    path = Path(path)
    expected = " or ".join(formats)
    if path.is_file() and path.stat().st_size == 0:
        raise CheckpointError(f"{path}: the file is empty (expected a {expected} file)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except (FileNotFoundError, IsADirectoryError, PermissionError):
        raise  # OSError with the path in it: not a damaged file
    except Exception as exc:  # a damaged file makes torch raise almost any type
        raise CheckpointError(
            f"{path}: not a readable {expected} file; it is damaged, truncated or not a torch "
            f"file ({_describe(exc)})"
        ) from None
    found = state.get("format") if isinstance(state, dict) else type(state).__name__
    if found not in formats:
        raise CheckpointError(f"{path}: expected a {expected} file, found {found!r}")
    return state


def _require(path, state: dict[str, Any], keys: tuple[str, ...], kind: str) -> None:
    missing = [k for k in keys if k not in state]
    if missing:
        raise CheckpointError(
            f"{path}: the {kind} file lacks {', '.join(missing)}; it is damaged or was not "
            "written by cdrloa"
        )


@contextmanager
def _state_errors(path, kind: str):
    """What a damaged state makes the loaders raise -> ``CheckpointError`` naming the file."""
    try:
        yield
    except CheckpointError:
        raise
    except (KeyError, TypeError, ValueError, RuntimeError, AttributeError, IndexError) as exc:
        raise CheckpointError(
            f"{path}: the {kind} state does not fit a cdrloa DQN ({_describe(exc)}); the file "
            "is damaged or was written by an incompatible version"
        ) from None
