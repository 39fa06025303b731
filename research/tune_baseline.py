"""Tune ModelPredictiveController on a tuning stream of random scenarios; compare it with
RuleBasedController.

The tuning set is ``random_scenario(rng)`` drawn in turn from
``rng = np.random.default_rng([seed, TUNING_TAG])``: a stream that neither training (the env's
``np_random`` seeded with episode seeds 0, 1, ...) nor validation
(``cdrloa.world.sets``: ``[SEED, HELD_OUT_TAG]``) draws from. Every candidate flies the
same scenarios calm and with the disturbance (env kwarg ``disturbance=True``), from rest, 50
steps of 0.5 s, in ``obs_mode="relative"``. It is picked by the mean of the two success rates,
success as ``cdrloa.training.evaluation`` defines it: the goal disc entered at some step and no
collision in the whole episode. The tables also give success judged only up to the first goal entry.

Search: one pass of coordinate descent over ``GRID`` in its order, from the hand-picked
``START`` (the values found while designing the controller on a scratch stream
``[0, 0x7E57]``, also disjoint from training and validation): each parameter in turn takes the
grid value with the best mean success, the others held; a tie keeps the current value. Then
``max_speed`` (the speed/safety trade-off) is swept once more under the others' final values,
and the values that ended on the edge of their grid with a trend toward it are tried further
out (``EDGE``). ``width`` (32) is not searched: it costs CPU, and wider beams changed little
while designing. With 100 scenarios per condition one episode is 0.5 % of the mean, so
differences of a point or two are within the noise; the ranking of speeds is not.

Run (from the checkout, venv active)::

    python research/tune_baseline.py              # the search: ~17 CPU-min, 22 x 200 episodes
    python research/tune_baseline.py --evaluate   # the defaults and the rule, tuning set
    python research/tune_baseline.py --evaluate --set max_speed=1.0   # one variant
    python research/tune_baseline.py --held-out   # defaults frozen: validation's random:200

The search as run (100 tuning scenarios, seed 0; "1st" = success judged up to the first goal
entry, equal to success throughout here; mean = mean of the calm and disturbed success; CPU
seconds for the 200 episodes)::

    candidate                       calm: succ 1st  coll  t/o  disturbed: succ 1st coll t/o  mean
    START (1.15, 0.3, 0.3, 20, 0.5, 8)  0.93 0.93 0.04 0.03        0.84 0.84 0.10 0.06  0.885
    max_speed=1.0                       0.94 0.94 0.00 0.06        0.91 0.91 0.00 0.09  0.925
    max_speed=1.1   *                   0.93 0.93 0.02 0.05        0.93 0.93 0.03 0.04  0.930
    max_speed=1.2                       0.89 0.89 0.09 0.02        0.85 0.85 0.10 0.05  0.870
    max_speed=1.3                       0.81 0.81 0.17 0.02        0.76 0.76 0.21 0.03  0.785
    route_inflate=0.15  *               0.95 0.95 0.02 0.03        0.92 0.92 0.04 0.04  0.935
    route_inflate=0.5                   0.89 0.89 0.03 0.08        0.87 0.87 0.03 0.10  0.880
    margin=0.15     *                   0.96 0.96 0.03 0.01        0.96 0.96 0.03 0.01  0.960
    margin=0.5                          0.67 0.67 0.02 0.31        0.66 0.66 0.03 0.31  0.665
    w_clear=10      *                   0.97 0.97 0.03 0.00        0.96 0.96 0.03 0.01  0.965
    w_clear=40                          0.97 0.97 0.03 0.00        0.96 0.96 0.03 0.01  0.965
    w_heading=0.25                      0.98 0.98 0.01 0.01        0.95 0.95 0.05 0.00  0.965
    w_heading=1.0                       0.98 0.98 0.02 0.00        0.95 0.95 0.03 0.02  0.965
    horizon=6       *                   0.97 0.97 0.03 0.00        0.98 0.98 0.02 0.00  0.975
    horizon=10                          0.98 0.98 0.02 0.00        0.97 0.97 0.02 0.01  0.975
    max_speed=1.0   *  (second sweep)   0.97 0.97 0.00 0.03        0.99 0.99 0.01 0.00  0.980
    max_speed=1.15                      0.94 0.94 0.06 0.00        0.93 0.93 0.06 0.01  0.935
    max_speed=1.2                       0.90 0.90 0.10 0.00        0.90 0.90 0.10 0.00  0.900
    max_speed=1.3                       0.79 0.79 0.21 0.00        0.81 0.81 0.19 0.00  0.800
    max_speed=0.9   *  (edge)           0.98 0.98 0.00 0.02        1.00 1.00 0.00 0.00  0.990
    max_speed=0.8      (edge)           0.97 0.97 0.00 0.03        0.96 0.96 0.00 0.04  0.965
    margin=0.05        (edge)           1.00 1.00 0.00 0.00        0.98 0.98 0.00 0.02  0.990
    route_inflate=0.05 (edge)           0.99 0.99 0.00 0.01        0.99 0.99 0.00 0.01  0.990

    * = taken. Chosen (the controller's defaults): max_speed=0.9, route_inflate=0.15,
    margin=0.15, w_clear=10, w_heading=0.5, horizon=6 (width=32). Search CPU ~17 min.

On the same tuning set RuleBasedController scores 0.31 calm (0.44 collided, 0.25 timed out)
and 0.32 disturbed (0.41, 0.27).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from functools import partial

import gymnasium as gym
import numpy as np

import cdrloa
from cdrloa.control.mpc import ModelPredictiveController
from cdrloa.control.rule_based import RuleBasedController
from cdrloa.training.evaluation import run_episode
from cdrloa.world.layouts import random_scenario
from cdrloa.world.sets import HELD_OUT_TAG, parse_scenarios

TUNING_TAG = 0xBA5E1  # the tuning stream's tag: not HELD_OUT_TAG, not a training seed stream
assert TUNING_TAG != HELD_OUT_TAG

START = {
    "max_speed": 1.15,
    "route_inflate": 0.3,
    "margin": 0.3,
    "w_clear": 20.0,
    "w_heading": 0.5,
    "horizon": 8,
}
GRID = {
    "max_speed": (1.0, 1.1, 1.15, 1.2, 1.3),
    "route_inflate": (0.15, 0.3, 0.5),
    "margin": (0.15, 0.3, 0.5),
    "w_clear": (10.0, 20.0, 40.0),
    "w_heading": (0.25, 0.5, 1.0),
    "horizon": (6, 8, 10),
}
# After the pass: a parameter whose value ended at the edge of its grid, with a trend toward
# it, is tried further out (w_clear and horizon were flat across their grids: not extended)
EDGE = {"max_speed": (0.9, 0.8), "margin": (0.05,), "route_inflate": (0.05,)}
CONDITIONS = (("calm", False), ("disturbed", True))


def tuning_set(n: int, seed: int = 0) -> list:
    rng = np.random.default_rng([seed, TUNING_TAG])
    return [random_scenario(rng, name=f"tuning-{seed}-{i}") for i in range(n)]


@dataclass
class Outcome:
    """Rates over a scenario set, one condition."""

    success: float  # goal entered, no collision in the whole episode (the env's definition)
    success_first: float  # goal entered before any collision (judged up to the first entry)
    collided: float  # a collision at some step
    timeout: float  # neither goal nor collision in the 50 steps
    cpu: float  # controller + simulation CPU seconds

    def cells(self) -> str:
        return (
            f"{self.success:.3f} | {self.success_first:.3f} | {self.collided:.3f} | "
            f"{self.timeout:.3f}"
        )


def fly(env, policy, scenario) -> tuple[bool, bool, bool]:
    """One episode of ``cdrloa.training.evaluation.run_episode`` on ``scenario``: (reached,
    collided, collided before the first goal entry, or at its step)."""
    r = run_episode(env, policy, None, scenario=scenario)
    first_collision, first_reach = r.first_collision_step, r.first_reach_step
    before = first_collision is not None and (first_reach is None or first_collision <= first_reach)
    return r.reached, r.collided, before


def evaluate(make_controller, scenarios, disturbance: bool) -> Outcome:
    env = gym.make(cdrloa.ENV_ID, scenario="random", obs_mode="relative", disturbance=disturbance)
    try:
        controller = make_controller(env)
        start = time.process_time()
        runs = np.array([fly(env, controller.predict, s) for s in scenarios])
        cpu = time.process_time() - start
    finally:
        env.close()
    reached, collided, collided_first = runs.T
    return Outcome(
        success=float(np.mean(reached & ~collided)),
        success_first=float(np.mean(reached & ~collided_first)),
        collided=float(np.mean(collided)),
        timeout=float(np.mean(~reached & ~collided)),
        cpu=cpu,
    )


def evaluate_both(make_controller, scenarios) -> dict[str, Outcome]:
    return {name: evaluate(make_controller, scenarios, d) for name, d in CONDITIONS}


def objective(outcomes: dict[str, Outcome]) -> float:
    return float(np.mean([o.success for o in outcomes.values()]))


def search(scenarios) -> tuple[dict, dict[str, Outcome]]:
    """Coordinate descent over GRID; returns the chosen parameters and their outcomes."""
    cache: dict[tuple, dict[str, Outcome]] = {}

    def score(params: dict, label: str) -> float:
        key = tuple(sorted(params.items()))
        if key not in cache:
            make = partial(ModelPredictiveController.from_env, **params)
            cache[key] = evaluate_both(make, scenarios)
            calm, disturbed = cache[key]["calm"], cache[key]["disturbed"]
            print(
                f"| {label} | {calm.cells()} | {disturbed.cells()} | "
                f"{objective(cache[key]):.3f} | {calm.cpu + disturbed.cpu:.0f} |",
                flush=True,
            )
        return objective(cache[key])

    best = dict(START)
    best_score = score(best, "start " + ", ".join(f"{k}={v}" for k, v in best.items()))
    sweeps = [(name, GRID[name]) for name in (*GRID, "max_speed")] + list(EDGE.items())
    for name, values in sweeps:
        for value in values:
            if value == best[name]:
                continue
            trial = {**best, name: value}
            s = score(trial, f"{name}={value}")
            if s > best_score:
                best, best_score = trial, s
        print(f"  -> {name} = {best[name]} (mean success {best_score:.3f})", flush=True)
    return best, cache[tuple(sorted(best.items()))]


TABLE_HEAD = (
    "| candidate | calm success | calm success to 1st entry | calm collided | calm timeout | "
    "disturbed success | disturbed success to 1st entry | disturbed collided | "
    "disturbed timeout | mean success | CPU s |\n"
    "|---|---|---|---|---|---|---|---|---|---|---|"
)


def comparison(scenarios, label: str, params: dict | None = None, known=None) -> str:
    """Both controllers (ours with ``params``, default: its defaults; ``known``: its outcomes,
    already measured) on ``scenarios``."""
    params = params or {}
    lines = [
        f"{label}: {len(scenarios)} scenarios, calm and disturbed",
        "",
        "| controller | condition | success | success to 1st entry | collided | timeout |",
        "|---|---|---|---|---|---|",
    ]
    ours = known or evaluate_both(partial(ModelPredictiveController.from_env, **params), scenarios)
    rule = evaluate_both(RuleBasedController.from_env, scenarios)
    for name, outcomes in (("ModelPredictiveController", ours), ("RuleBasedController", rule)):
        for condition, outcome in outcomes.items():
            lines.append(f"| {name} | {condition} | {outcome.cells()} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=100, help="tuning scenarios (default 100)")
    parser.add_argument("--seed", type=int, default=0, help="tuning stream seed (default 0)")
    parser.add_argument(
        "--evaluate", action="store_true", help="no search: the defaults and the rule, tuning set"
    )
    parser.add_argument(
        "--held-out", action="store_true", help="the defaults and the rule on validation random:200"
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="with --evaluate or --held-out: override a default (repeatable)",
    )
    args = parser.parse_args()
    overrides = dict(_assignment(a) for a in args.set)

    if args.held_out:
        scenarios = parse_scenarios("random:200")
        print(comparison(scenarios, "held out (validation random:200)", overrides))
        return
    scenarios = tuning_set(args.n, args.seed)
    best, known = overrides, None
    if not args.evaluate:
        start = time.process_time()
        print(f"search on {args.n} tuning scenarios (seed {args.seed}, tag {TUNING_TAG:#x})")
        print(TABLE_HEAD)
        best, known = search(scenarios)
        print(f"chosen: {best}  (search CPU {time.process_time() - start:.0f} s)")
    print(comparison(scenarios, f"tuning set (seed {args.seed}, tag {TUNING_TAG:#x})", best, known))


def _assignment(text: str) -> tuple[str, float | int]:
    name, _, value = text.partition("=")
    if name not in GRID or not value:
        raise SystemExit(f"--set {text!r}: expected NAME=VALUE with NAME one of {list(GRID)}")
    return name, int(value) if name == "horizon" else float(value)


if __name__ == "__main__":
    main()
