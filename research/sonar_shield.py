"""A sonar shield over a trained policy, flown in the validator's closed loop: the greedy action
among those the shield allows, against the policy alone, on the same scenarios.

The kept policies collide mostly going astern into an obstacle they saw on a stern beam
(``research/collision_anatomy.py``). The shield forbids the actions that lower the thrust
while the vessel goes astern (surge u < 0; any surge with ``--any-surge``) and a stern-sector
beam reads closer than ``--distance`` (with ``--bow``, also those that raise it while a
bow-sector beam does); with both sectors close it forbids nothing. It reads only the sonar the
policy reads; it is a hand-coded runtime filter, not learned, and a figure with it says so.

Run: ``python research/sonar_shield.py RUN_DIR [--distance D ...] [--sector K] [--bow]
[--any-surge] [--scenarios S] [--disturbance G]``. The default scenarios are a stream of their
own (seed 11) for tuning the distance, not the test set.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from policy_ensemble import ensemble_policy, mean_q_values, rates

from cdrloa.agent.dqn import DQN
from cdrloa.env.observation import ACTIONS, ObservationConfig
from cdrloa.export.metadata import metadata_for
from cdrloa.export.run import load_run
from cdrloa.world.sets import parse_scenarios

LOWERS_THRUST = np.array([thrust < 0 for thrust, _ in ACTIONS])


def sector_beams(n_beams: int, centre: int, half_width: int) -> np.ndarray:
    """Indices of the beams within ``half_width`` beams of beam ``centre`` (0 dead astern)."""
    return np.array([(centre + k) % n_beams for k in range(-half_width, half_width + 1)])


def shielded_policy(
    agent: DQN,
    config: ObservationConfig,
    distance: float,
    half_width: int,
    bow: bool,
    any_surge: bool,
):
    """(B, frames, features) -> (B,) actions: the argmax of the Q-values the shield allows."""
    stern = sector_beams(config.n_beams, 0, half_width)
    ahead = sector_beams(config.n_beams, config.n_beams // 2, half_width)
    threshold = distance / config.sonar_range  # the frame holds range / sonar_range
    surge, first_beam = config.features.index("u"), config.features.index("sonar_0")

    def act(obs: np.ndarray) -> np.ndarray:
        q = mean_q_values([agent], obs)
        newest = np.asarray(obs)[:, 0]  # row 0: the newest frame
        sonar = newest[:, first_beam : first_beam + config.n_beams]
        stern_close = sonar[:, stern].min(axis=1) < threshold
        if not any_surge:
            stern_close &= newest[:, surge] < 0.0
        bow_close = sonar[:, ahead].min(axis=1) < threshold if bow else np.zeros_like(stern_close)
        forbid = np.zeros_like(q, dtype=bool)
        forbid[stern_close & ~bow_close] |= LOWERS_THRUST
        forbid[bow_close & ~stern_close] |= ~LOWERS_THRUST
        q[forbid] = -np.inf
        return q.argmax(axis=1).astype(np.int64) + agent._action_start

    return act


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a run directory with its policy.pt")
    parser.add_argument(
        "--distance", type=float, nargs="+", default=[1.0], help="shield distances [m] to try"
    )
    parser.add_argument("--sector", type=int, default=1, help="beams each side of the centre")
    parser.add_argument("--bow", action="store_true", help="shield the bow sector too")
    parser.add_argument(
        "--any-surge", action="store_true", help="shield the stern sector going ahead too"
    )
    parser.add_argument("--scenarios", default="certified:1000:11")
    parser.add_argument("--disturbance", type=float, default=0.0, help="gain")
    args = parser.parse_args()
    metadata = metadata_for(load_run(args.run))
    config = metadata.observation_config()
    if config.obs_mode != "relative":
        raise SystemExit(f"{args.run}: observes in {config.obs_mode} mode; the shield reads beams")
    if any(not 0 < d <= config.sonar_range for d in args.distance):
        raise SystemExit(f"--distance {args.distance}: each must be in (0, {config.sonar_range}] m")
    if not 0 <= args.sector < config.n_beams // 4:
        raise SystemExit(f"--sector {args.sector}: must be in [0, {config.n_beams // 4})")
    agent = DQN.load(args.run / "policy.pt")
    scenarios = parse_scenarios(args.scenarios)
    print(
        f"{args.scenarios}, disturbance gain {args.disturbance:g}, stern sector ±{args.sector} "
        f"beams{' and bow' if args.bow else ''}, "
        f"{'any surge' if args.any_surge else 'going astern'}: success / collisions"
    )
    success, collision = rates(ensemble_policy([agent]), metadata, scenarios, args.disturbance)
    print(f"  no shield: {success:.3f} / {collision:.3f}")
    for distance in args.distance:
        act = shielded_policy(agent, config, distance, args.sector, args.bow, args.any_surge)
        success, collision = rates(act, metadata, scenarios, args.disturbance)
        print(f"  shield at {distance:g} m: {success:.3f} / {collision:.3f}")


if __name__ == "__main__":
    main()
