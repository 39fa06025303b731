"""Where a policy's collisions happen: for each collided episode of a validation report, the
vessel's motion and the struck obstacle's bearing at the collision step.

Replays the report's collided episodes in the env (the validator's loop is the env bit for bit,
``tests/test_validate.py``) with the exported policy, and prints the share of collisions going
astern (surge u < 0), with the obstacle abaft the beam (|bearing| > 90 deg) and with the struck
obstacle on a sonar beam one step before the collision (seen, not slipped between two beams),
and quantiles.

Run: ``python research/collision_anatomy.py RUN_DIR POLICY.onnx REPORT_DIR [--scenarios S]
[--disturbance G] [--actuation-delay D]``, with the REPORT_DIR that ``cdrloa validate --report``
wrote for the same policy, scenarios, disturbance and delay (default: certified:1000, calm, no
delay). The replay fixes the delay and the sensor latency (0) whatever ranges the run trained
under, as the validator does.
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path

import gymnasium as gym
import numpy as np

import cdrloa
from cdrloa.policy.onnx_policy import OnnxPolicy
from cdrloa.training.config import load_config
from cdrloa.world.geometry import sonar_ranges, wrap_angle
from cdrloa.world.sets import parse_scenarios


def collision_step(env, policy, scenario) -> tuple[float, float, float, float, float] | None:
    """(bearing of the struck obstacle [deg], surge u, sway v, yaw rate r) at the first
    collision, and what the sonar read on that obstacle alone one step before (``sonar_range``:
    no beam on it). None when the replay ends without a collision (it did not repeat the
    report's episode)."""
    unwrapped = env.unwrapped
    obs, _ = env.reset(seed=0, options={"scenario": scenario})
    obstacles = scenario.obstacle_array()
    while True:
        before = unwrapped.plant.state.copy()
        obs, _, terminated, truncated, info = env.step(policy(obs))
        if info["collided"] or terminated or truncated:
            break
    if not info["collided"]:
        return None
    x, y, psi, u, v, r = unwrapped.plant.state
    gaps = np.hypot(obstacles[:, 0] - x, obstacles[:, 1] - y) - 2 * obstacles[:, 2]
    struck = obstacles[int(np.argmin(gaps))]
    bearing = wrap_angle(math.atan2(struck[1] - y, struck[0] - x) - psi)
    read = sonar_ranges(
        before[0], before[1], before[2], struck[None], unwrapped.beam_angles, unwrapped.sonar_range
    ).min()
    return math.degrees(bearing), float(u), float(v), float(r), float(read)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="the run directory (its env settings)")
    parser.add_argument("policy", type=Path, help="its exported policy.onnx")
    parser.add_argument("report", type=Path, help="the validation report directory")
    parser.add_argument("--scenarios", default="certified:1000")
    parser.add_argument("--disturbance", type=float, default=0.0, help="gain")
    parser.add_argument("--actuation-delay", type=float, default=0.0, help="s")
    args = parser.parse_args()
    with open(args.report / "episodes.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["family"] == "nominal"]
    scenarios = {s.name: s for s in parse_scenarios(args.scenarios)}
    env_settings = {
        k: v for k, v in load_config(args.run / "config.toml").env.items() if k != "scenario"
    }
    fixed = dict(
        disturbance=args.disturbance, actuation_delay=args.actuation_delay, sensor_latency=0.0
    )
    env = gym.make(cdrloa.ENV_ID, **{**env_settings, **fixed})
    policy = OnnxPolicy(args.policy)
    replays = [
        collision_step(env, policy, scenarios[r["scenario"]])
        for r in rows
        if r["collision"] == "True"
    ]
    env.close()
    hits = [h for h in replays if h is not None]
    if len(hits) < len(replays):
        print(
            f"{len(replays) - len(hits)} of the report's collisions did not repeat in the replay: "
            "are the report's policy, scenarios, disturbance and delay these?"
        )
    if not hits:
        print(f"no collisions in {len(rows)} episodes")
        return
    bearing, u, v, r, read = (np.array(c) for c in zip(*hits, strict=True))
    seen = read < env.unwrapped.sonar_range
    print(
        f"{len(hits)} collisions in {len(rows)} episodes: going astern (u < 0) "
        f"{np.mean(u < 0):.2f}, obstacle abaft the beam (|bearing| > 90 deg) "
        f"{np.mean(np.abs(bearing) > 90):.2f}, struck obstacle on a beam one step before "
        f"{np.mean(seen):.2f}"
    )
    for name, values in (
        ("|bearing| deg", np.abs(bearing)),
        ("u m/s", u),
        ("v m/s", v),
        ("|r| rad/s", np.abs(r)),
        ("beam range on it one step before, m", read[seen]),
    ):
        q = np.percentile(values, [10, 25, 50, 75, 90])
        print(f"  {name}: 10/25/50/75/90 % = " + " / ".join(f"{x:.2f}" for x in q))


if __name__ == "__main__":
    main()
