"""DAgger from a privileged teacher into one Q-network-shaped student (``method = "distill"``).

Each iteration flies episodes in which the teacher (``PrivilegedMPC``: the true layout, state,
delay line and disturbance) scores the four actions at every state visited, and each step is the
teacher's action with probability ``teacher_share`` (else the student's greedy one): the states
come more and more from the student's own mistakes, and the teacher says how to recover from
each (Ross et al. 2011). Every labelled state is kept; after each iteration the student is
fitted to all of them, by cross-entropy to the soft targets softmax(-scores / temperature), so
that near-equal actions share the target and the student's outputs are logits of the teacher's
preference (Rusu et al. 2016 distil Q-values the same way, at a low temperature)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..control.privileged_mpc import PrivilegedMPC
from .config import ConfigError
from .lanes import EnvLanes, Episode
from .student_config import DistillSettings

# what a pruned action scores when others kept scores: far beyond any kept one
_UNSCORED = 1e3
# the teacher's score spread beyond which a state weighs no more (a predicted collision
# scores ~1000; open water spreads below 1)
_SPREAD_CAP = 10.0


@dataclass
class Labelled:
    """The states of one iteration's rollouts and the teacher's scores of their actions."""

    observations: np.ndarray  # (N, frames, features) float32
    scores: np.ndarray  # (N, 4) float64, lower is better

    def __len__(self) -> int:
        return len(self.observations)


def make_teachers(lanes: EnvLanes, settings: DistillSettings) -> list[PrivilegedMPC]:
    """One teacher per lane; settings it does not take are the run config's fault."""
    try:
        return [PrivilegedMPC.from_env(env, **settings.teacher_settings) for env in lanes.envs]
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"distill.teacher_settings: {exc}") from None


def rollouts(
    lanes: EnvLanes,
    teachers: list[PrivilegedMPC],
    student: torch.nn.Module,
    seeds: list[int],
    share: float,
    rng: np.random.Generator,
) -> tuple[list[Episode], Labelled]:
    """Fly ``seeds`` (in batches of the lanes), label every state with the teacher's scores,
    act with the teacher with probability ``share`` per step, else with the student."""
    observations, scores = [], []

    def act(obs: np.ndarray, index: np.ndarray) -> np.ndarray:
        teacher = np.stack([teachers[i].scores(o) for o, i in zip(obs, index, strict=True)])
        observations.append(obs)
        scores.append(teacher)
        chosen = np.argmin(teacher, axis=1)
        by_student = rng.random(len(index)) >= share
        if by_student.any():
            chosen[by_student] = greedy(student, obs[by_student])
        return chosen

    episodes = lanes.run_all(seeds, act)
    return episodes, Labelled(np.concatenate(observations), np.concatenate(scores))


def greedy(net: torch.nn.Module, obs: np.ndarray) -> np.ndarray:
    with torch.inference_mode():
        return net(torch.as_tensor(obs)).argmax(dim=1).numpy()


def soft_targets(scores: np.ndarray, temperature: float) -> np.ndarray:
    """softmax(-scores / temperature) per row; an action the search pruned (+inf) gets the
    worst kept score + ``_UNSCORED``, i.e. no weight."""
    finite = np.isfinite(scores)
    worst = np.max(np.where(finite, scores, -np.inf), axis=1, keepdims=True)
    s = np.where(finite, scores, worst + _UNSCORED)
    z = -(s - s.min(axis=1, keepdims=True)) / temperature
    p = np.exp(z)
    return (p / p.sum(axis=1, keepdims=True)).astype(np.float32)


def state_weights(scores: np.ndarray, critical_weight: float) -> np.ndarray:
    """1 + ``critical_weight`` x min(worst kept score - best, ``_SPREAD_CAP``) per row."""
    finite = np.isfinite(scores)
    worst = np.max(np.where(finite, scores, -np.inf), axis=1)
    best = np.min(np.where(finite, scores, np.inf), axis=1)
    spread = np.where(finite.any(axis=1), np.minimum(worst - best, _SPREAD_CAP), 0.0)
    return (1.0 + critical_weight * spread).astype(np.float32)


def fit(
    student: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    data: list[Labelled],
    settings: DistillSettings,
    generator: torch.Generator,
) -> float:
    """``settings.epochs`` passes over all the labelled states; the mean loss of the last."""
    x = torch.as_tensor(np.concatenate([d.observations for d in data]))
    scores = np.concatenate([d.scores for d in data])
    p = torch.as_tensor(soft_targets(scores, settings.temperature))
    w = None
    if settings.critical_weight:
        w = torch.as_tensor(state_weights(scores, settings.critical_weight))
    n, total = len(x), 0.0
    for _ in range(settings.epochs):
        order = torch.randperm(n, generator=generator)
        total = 0.0
        for i in range(0, n, settings.batch_size):
            idx = order[i : i + settings.batch_size]
            per_state = -(p[idx] * torch.log_softmax(student(x[idx]), dim=1)).sum(dim=1)
            loss = per_state.mean() if w is None else (w[idx] * per_state).sum() / w[idx].sum()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            total += loss.item() * len(idx)
    return total / n
