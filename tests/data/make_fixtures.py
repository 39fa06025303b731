"""Regenerates the small training runs under tests/data/runs/ that the tests export, validate
and co-simulate (not the studies' runs, which the tests do not read).

Each run is trained with a small Q-network (the agent's ``conv_channels`` / ``hidden``) so its
policy file is a few KB, and checked for what the tests assume of it before it is kept; a run
that fails its check is followed by the next attempt (another seed or more episodes). Only
what the tests read is kept: ``config.toml``, ``policy.pt`` (and ``last_policy.pt`` where the
run selects its policy) and ``summary.json``.

- ``paper``: paper observation, the basic reward, trained with the disturbance (the
  reproduction's ``basic-disturbed`` settings: guided, perturbed starts, a verified policy
  kept). The tests take it to reach the goal of the paper scenario without a collision, calm
  and at disturbance gains 0.5, 1 and 2, and to fail (colliding) on random layouts.
- ``relative``: relative observation (16 beams, 3 m), the ``random-relative`` preset. The tests
  take it to fly random layout ``random_scenario(default_rng(3))`` at gain 1 without a
  collision.
- ``long-sonar-seed0``, ``long-sonar-seed1``: relative observation with 32 beams reaching 5 m,
  named ``generalise-long-sonar`` (seeds 0 and 1), the members of the ensemble tests; seed 0
  selects its policy, so it has a ``last_policy.pt`` that acts otherwise than ``policy.pt``.

Run: ``python tests/data/make_fixtures.py [NAME ...]`` (a few minutes on two cores).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

import gymnasium as gym
import numpy as np

import cdrloa
from cdrloa.agent import DQN
from cdrloa.training.config import TrainConfig
from cdrloa.training.evaluation import run_episode
from cdrloa.training.presets import preset
from cdrloa.training.train import train
from cdrloa.world.layouts import random_scenario

RUNS = Path(__file__).resolve().parent / "runs"
SMALL = {"conv_channels": [8, 8], "hidden": 32}  # the network: a few KB of weights
KEPT = ("config.toml", "policy.pt", "last_policy.pt", "summary.json")


def _small(config: TrainConfig, agent: dict | None = None, **changes) -> TrainConfig:
    return config.replace(agent={**config.agent, **(agent or {}), **SMALL}, **changes)


def paper_config(episodes: int, seed: int) -> TrainConfig:
    base = preset("paper-disturbed")
    return _small(
        base,
        name="basic-disturbed",
        seed=seed,
        episodes=episodes,
        verification_starts=80,
        selection_target=0.95,
        extra_episodes=episodes,
    )


def relative_config(episodes: int, seed: int = 0) -> TrainConfig:
    return _small(preset("random-relative"), seed=seed, episodes=episodes)


def long_sonar_config(episodes: int, seed: int) -> TrainConfig:
    base = preset("generalise-long-sonar")
    layouts = list(range(1_000_000_000, 1_000_000_010))  # the preset's validation layouts, 10
    return _small(
        base,
        seed=seed,
        episodes=episodes,
        curriculum_episodes=episodes // 2,
        eval_every=episodes // 4,
        checkpoint_every=episodes // 4,
        eval_seeds=layouts,
        selection_seeds=layouts if seed == 0 else [],
        success_threshold=0.5,
        agent={"buffer_size": 50_000, "eps_decay": 50 * episodes // 2},
    )


def _validate(run: Path, scenarios: str, **kwargs):
    """The run's torch policy in the validator's closed loop (as the tests fly its export)."""
    from cdrloa.validate.command import validate

    return validate(run=run, scenarios=scenarios, figures=False, progress=False, **kwargs)


def check_paper(run: Path, config: TrainConfig) -> list[str]:
    """What tests/test_pytest_plugin.py, docs/examples and tests/test_validate.py take it to do."""
    problems = []
    outcome = _validate(run, "paper", disturbance="on", families=["disturbance"])
    for result in outcome.results:  # nominal (gain 1), then gains 0, 0.5, 1, 2
        (episode,) = result.episodes
        if not episode.success:
            problems.append(f"paper scenario, {result.label}: no success")
    (nominal,) = outcome.results[0].episodes
    if not (nominal.time_to_goal <= 15.0 and nominal.min_clearance >= 0.4):
        problems.append(
            f"paper scenario at gain 1: {nominal.time_to_goal} s to the goal, "
            f"min clearance {nominal.min_clearance:.2f} m (want <= 15 s, >= 0.4 m)"
        )
    random = _validate(run, "random:20").results[0].episodes
    collided, failed = sum(e.collision for e in random), sum(not e.success for e in random)
    if collided < 3 or failed < 5:
        problems.append(f"random:20: {collided} collisions, {failed} failures (want >= 3, >= 5)")
    return problems


def check_relative(run: Path, config: TrainConfig) -> list[str]:
    """tests/test_cosim.py flies random_scenario(default_rng(3)) at gain 1: no collision."""
    env = gym.make(cdrloa.ENV_ID, **{**config.env, "disturbance": 1.0})
    scenario = random_scenario(np.random.default_rng(3))
    r = run_episode(env, DQN.load(run / "policy.pt").predict, 0, scenario=scenario)
    env.close()
    return [] if (not r.collided and r.path_length > 2.0) else [f"random layout 3: {r}"]


def check_long_sonar(run: Path, config: TrainConfig) -> list[str]:
    """tests/test_export_ensemble.py: seed 0's kept and last policies act otherwise on
    certified:5, and the ensemble's recorded episodes hold >= 500 observations."""
    if config.seed != 0:
        return []
    if not (run / "last_policy.pt").exists():
        return ["no last_policy.pt: the run kept its last weights"]
    kept = _validate(run, "certified:5").results[0].traces
    last = _validate(run / "last_policy.pt", "certified:5").results[0].traces
    if all(np.array_equal(a.actions, b.actions) for a, b in zip(kept, last, strict=True)):
        return ["policy.pt and last_policy.pt fly certified:5 alike"]
    return []


# name -> (config, its check, the attempts in order: (episodes, seed)). Training repeats bit for
# bit on one machine, not across machines, so another machine may need a later attempt. Here
# the paper run's seed 0 kept a policy that failed at gain 0.5 (1000 and 1500 episodes); seed 1
# passed at 1000. The ensemble members' seeds are fixed (their names are asserted).
FIXTURES = {
    "paper": (paper_config, check_paper, ((1000, 1), (1000, 2), (1000, 3), (1500, 0))),
    "relative": (relative_config, check_relative, ((300, 0), (600, 0), (1000, 0))),
    "long-sonar-seed0": (long_sonar_config, check_long_sonar, ((400, 0), (800, 0))),
    "long-sonar-seed1": (long_sonar_config, check_long_sonar, ((400, 1),)),
}


def make(name: str) -> None:
    make_config, check, attempts = FIXTURES[name]
    for episodes, seed in attempts:
        config = make_config(episodes, seed)
        with tempfile.TemporaryDirectory() as tmp:
            run = Path(tmp) / name
            train(config, run, progress=False)
            problems = check(run, config)
            if problems:
                print(f"{name}, {episodes} episodes, seed {seed}: {'; '.join(problems)}")
                continue
            target = RUNS / name
            shutil.rmtree(target, ignore_errors=True)
            target.mkdir(parents=True)
            for file in KEPT:
                if (run / file).exists():
                    shutil.copy2(run / file, target / file)
            sizes = ", ".join(f"{p.name} {p.stat().st_size} B" for p in sorted(target.iterdir()))
            print(f"{name}: {episodes} episodes, seed {seed} -> {target} ({sizes})")
            return
    sys.exit(f"{name}: none of the attempts {attempts} gave a run that passes its check")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", help=f"of {', '.join(FIXTURES)} (default: all)")
    names = parser.parse_args().names or list(FIXTURES)
    unknown = sorted(set(names) - set(FIXTURES))
    if unknown:
        parser.error(f"no fixture {unknown}; there are {list(FIXTURES)}")
    for name in names:
        make(name)


if __name__ == "__main__":
    main()
