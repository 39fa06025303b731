"""PPO fine-tuning of the distilled student on the env's own reward (``[finetune]``).

Imitation stops where the student cannot see what the teacher sees (obstacles between beams,
the exact delay and disturbance): there the student can only average the teacher. Policy
gradient on the task's return lets it find, from its own observations, what works instead
(measured on the tuning stream: the distilled student alone succeeded in 78-92 % under the
training conditions, after PPO 94-100 %). Each update flies one episode per lane with actions
sampled from softmax(student logits), and steps the clipped surrogate (Schulman et al. 2017)
plus ``kl_weight`` x KL(distilled || student), which keeps what imitation taught; a separate
value network (the Q-network's architecture with one output) gives the GAE baseline.

With ``privileged_value`` the value network is also told the episode's drawn conditions
(actuation delay, sensor latency, disturbance gain), which the policy cannot see: an
asymmetric critic (Pinto et al. 2018), so the baseline stops averaging over worlds and the
advantages keep less of the world's luck. Only the policy is exported; its inputs do not change."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..agent.network import QNetwork
from .lanes import EnvLanes, Episode
from .student_config import FinetuneSettings

# what a privileged value network is told, per episode, and each one's typical scale
PRIVILEGED = (("actuation_delay", 0.5), ("sensor_latency", 0.2), ("disturbance_gain", 1.0))


def privileged_scale(obs_scale: np.ndarray) -> np.ndarray:
    """The value network's per-feature scale: the observation's, then the conditions'."""
    return np.concatenate([obs_scale, np.array([scale for _, scale in PRIVILEGED], np.float32)])


def value_inputs(states: np.ndarray, info: dict, privileged: bool) -> np.ndarray:
    """The value network's input for an episode's ``states`` (n, frames, features): the
    observations, with the drawn conditions appended to every frame when ``privileged``."""
    if not privileged:
        return states
    told = np.array([info[name] for name, _ in PRIVILEGED], np.float32)
    return np.concatenate([states, np.broadcast_to(told, (*states.shape[:-1], len(told)))], -1)


@dataclass
class Batch:
    observations: torch.Tensor
    value_observations: torch.Tensor
    actions: torch.Tensor
    log_probs: torch.Tensor
    advantages: torch.Tensor
    returns: torch.Tensor


def rollouts(
    lanes: EnvLanes, policy: QNetwork, seeds: list[int], generator: torch.Generator
) -> tuple[list[Episode], list[np.ndarray]]:
    """One episode per seed with actions sampled from the policy; the log-probabilities of the
    chosen actions, per episode."""
    log_probs: dict[int, list[float]] = {}

    def act(obs: np.ndarray, index: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            logp = torch.log_softmax(policy(torch.as_tensor(obs)), dim=1)
        chosen = torch.multinomial(logp.exp(), 1, generator=generator)[:, 0]
        for i, a, lp in zip(index, chosen, logp, strict=True):
            log_probs.setdefault(int(i), []).append(float(lp[a]))
        return chosen.numpy()

    episodes, per_episode = [], []
    for start in range(0, len(seeds), len(lanes)):
        batch = seeds[start : start + len(lanes)]
        log_probs.clear()
        episodes += lanes.run(batch, act)
        per_episode += [np.array(log_probs[i]) for i in range(len(batch))]
    return episodes, per_episode


def advantages(
    episodes: list[Episode], log_probs: list[np.ndarray], value: QNetwork, s: FinetuneSettings
) -> Batch:
    """GAE(gamma, lambda) per episode; a truncated episode bootstraps from its last state."""
    obs, value_obs, actions, logp, adv, ret = [], [], [], [], [], []
    for episode, lp in zip(episodes, log_probs, strict=True):
        states = np.stack([*episode.observations, episode.final_observation])
        told = value_inputs(states, episode.info, s.privileged_value)
        with torch.inference_mode():
            v = value(torch.as_tensor(told))[:, 0].numpy().astype(np.float64)
        if episode.terminated:
            v[-1] = 0.0
        rewards = np.asarray(episode.rewards)
        delta = rewards + s.gamma * v[1:] - v[:-1]
        a = np.zeros(len(rewards))
        running = 0.0
        for t in reversed(range(len(rewards))):
            running = delta[t] + s.gamma * s.gae_lambda * running
            a[t] = running
        obs.append(states[:-1])
        value_obs.append(told[:-1])
        actions.append(episode.actions)
        logp.append(lp)
        adv.append(a)
        ret.append(a + v[:-1])
    advantage = np.concatenate(adv)
    advantage = (advantage - advantage.mean()) / (advantage.std() + 1e-8)
    return Batch(
        torch.as_tensor(np.concatenate(obs)),
        torch.as_tensor(np.concatenate(value_obs)),
        torch.as_tensor(np.concatenate(actions)),
        torch.as_tensor(np.concatenate(logp), dtype=torch.float32),
        torch.as_tensor(advantage, dtype=torch.float32),
        torch.as_tensor(np.concatenate(ret), dtype=torch.float32),
    )


@dataclass
class Learners:
    """What an update changes: the policy, the value network and their optimisers, and the
    frozen distilled policy the KL term anchors to."""

    policy: QNetwork
    value: QNetwork
    anchor: QNetwork
    policy_optimizer: torch.optim.Optimizer
    value_optimizer: torch.optim.Optimizer


def update(
    learners: Learners,
    batch: Batch,
    s: FinetuneSettings,
    generator: torch.Generator,
    train_policy: bool,
) -> dict[str, float]:
    """``epochs`` passes of minibatch steps: the value network always, the policy when
    ``train_policy`` (after the warm-up). Returns the last minibatch's losses."""
    with torch.inference_mode():
        anchor = torch.log_softmax(learners.anchor(batch.observations), dim=1)
    n, stats = len(batch.actions), {}
    for _ in range(s.epochs):
        order = torch.randperm(n, generator=generator)
        for i in range(0, n, s.minibatch):
            idx = order[i : i + s.minibatch]
            predicted = learners.value(batch.value_observations[idx])[:, 0]
            value_loss = ((predicted - batch.returns[idx]) ** 2).mean()
            learners.value_optimizer.zero_grad()
            value_loss.backward()
            learners.value_optimizer.step()
            stats["value_loss"] = value_loss.item()
            if not train_policy:
                continue
            logp_all = torch.log_softmax(learners.policy(batch.observations[idx]), dim=1)
            logp = logp_all.gather(1, batch.actions[idx, None])[:, 0]
            ratio = torch.exp(logp - batch.log_probs[idx])
            a = batch.advantages[idx]
            surrogate = -torch.min(ratio * a, torch.clamp(ratio, 1 - s.clip, 1 + s.clip) * a)
            kl = (anchor[idx].exp() * (anchor[idx] - logp_all)).sum(dim=1)
            entropy = -(logp_all.exp() * logp_all).sum(dim=1)
            loss = (surrogate + s.kl_weight * kl - s.entropy * entropy).mean()
            learners.policy_optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(learners.policy.parameters(), s.max_grad_norm)
            learners.policy_optimizer.step()
            stats.update(policy_loss=loss.item(), kl=kl.mean().item())
    return stats
