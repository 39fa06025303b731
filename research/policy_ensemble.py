"""Q-value ensembles of trained policies, flown in the validator's closed loop: the greedy action
of the mean of the members' Q-values, against each member alone, on the same scenarios.

A lever measured in ``research/results/generalisation/levers.md`` (on the paper's sonar weaker
members pulled it down; on the long sonar it beat every member): ``python
research/policy_ensemble.py RUN_DIR MEMBER.pt [MEMBER.pt ...] [--scenarios S] [--disturbance
G] [--pessimism K]``. RUN_DIR gives the observation and plant settings (its policy
metadata); every member must observe and act alike. Any policy.pt can be a member (a run's
last policy too); the exported form of an ensemble is ``cdrloa export RUN RUN/last_policy.pt ...``.
The default scenarios are a held-out stream of their own (seed 7), not the test set.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from cdrloa.agent.dqn import DQN
from cdrloa.export.metadata import metadata_for
from cdrloa.export.run import load_run
from cdrloa.fmi import builder as fmu_builder
from cdrloa.validate.closed_loop import Conditions, PolicyLoop
from cdrloa.validate.runner import measure_episodes
from cdrloa.world.sets import parse_scenarios


def member_q_values(agents: list[DQN], obs: np.ndarray) -> torch.Tensor:
    """(B, frames, features) -> (members, B, actions)."""
    batch = torch.from_numpy(np.asarray(obs, dtype=np.float32))
    with torch.inference_mode():
        return torch.stack([a.policy_net(batch) for a in agents])


def mean_q_values(agents: list[DQN], obs: np.ndarray) -> np.ndarray:
    """(B, frames, features) -> (B, actions): the members' mean Q-values, a writable array."""
    return member_q_values(agents, obs).mean(dim=0).numpy()


def ensemble_policy(agents: list[DQN], pessimism: float = 0.0):
    """(B, frames, features) -> (B,) actions: argmax of the members' mean Q-values, less
    ``pessimism`` times their standard deviation across the members (0: the plain mean)."""
    start = agents[0]._action_start

    def act(obs: np.ndarray) -> np.ndarray:
        q = member_q_values(agents, obs)
        scores = q.mean(dim=0)
        if pessimism:
            scores = scores - pessimism * q.std(dim=0, unbiased=False)
        return scores.numpy().argmax(axis=1).astype(np.int64) + start

    return act


def rates(act, metadata, scenarios, gain: float) -> tuple[float, float]:
    loop = PolicyLoop(act, metadata, fmu_builder.ensure_fmu())
    try:
        traces = loop.run(scenarios, Conditions(disturbance_gain=gain))
    finally:
        loop.close()
    episodes = measure_episodes(
        traces, scenarios, metadata.control_interval, until_goal=metadata.ends_at_goal
    )
    n = len(episodes)
    return sum(e.success for e in episodes) / n, sum(e.collision for e in episodes) / n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a run directory (the observation and plant)")
    parser.add_argument("members", type=Path, nargs="+", help="policy.pt files to average")
    parser.add_argument("--scenarios", default="certified:1000:7")
    parser.add_argument("--disturbance", type=float, default=0.0, help="gain")
    parser.add_argument(
        "--pessimism",
        type=float,
        default=0.0,
        help="K: the ensemble acts on the Q-values' mean - K * their standard "
        "deviation across the members",
    )
    args = parser.parse_args()
    metadata = metadata_for(load_run(args.run))
    agents = [DQN.load(path) for path in args.members]
    for path, agent in zip(args.members, agents, strict=True):
        if agent.obs_shape != agents[0].obs_shape or agent.n_actions != agents[0].n_actions:
            raise SystemExit(
                f"{path}: observes {agent.obs_shape} with {agent.n_actions} "
                f"actions; {args.members[0]} {agents[0].obs_shape} with "
                f"{agents[0].n_actions}"
            )
    scenarios = parse_scenarios(args.scenarios)
    print(f"{args.scenarios}, disturbance gain {args.disturbance:g}: success / collisions")
    for path, agent in zip(args.members, agents, strict=True):
        success, collision = rates(ensemble_policy([agent]), metadata, scenarios, args.disturbance)
        print(f"  {path}: {success:.3f} / {collision:.3f}")
    if len(agents) > 1:
        act = ensemble_policy(agents, args.pessimism)
        success, collision = rates(act, metadata, scenarios, args.disturbance)
        print(
            f"  ensemble of {len(agents)}, pessimism {args.pessimism:g}: "
            f"{success:.3f} / {collision:.3f}"
        )


if __name__ == "__main__":
    main()
