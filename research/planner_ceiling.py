"""Certified scenarios and the privileged planner + tracker ceiling, with the real vessel FMU:

1. certification: how many ``random_scenario`` draws ``cdrloa.world.planner`` rejects and why (no
   path / too long), on the held-out stream that ``certified:N`` filters, at three margins and
   for a crowded generator variant; and the planner's time per certification;
2. the tracker (``cdrloa.control.tracker.PathTrackerController``) closed loop on ``certified:1000``
   (``parse_scenarios``, the validator's set), calm and with the disturbance (gain 1), in both
   obs modes, judged over the whole 50 steps and up to the first goal entry, with Wilson 95 %
   intervals; the rule-based floor beside it;
3. what the defaults rest on, all on the tuning stream (``[seed, TUNING_TAG]``, disjoint from
   training and validation): how far the vessel gets along its plan in 25 s (the horizon,
   ``DEFAULT_MAX_PATH_LENGTH``), how far it strays from the plan, how narrow a gap it threads
   (``DEFAULT_MARGIN``), and the one-parameter-at-a-time tuning sweep of the tracker.

Run: `python research/planner_ceiling.py` (one process, a few minutes; `--sections` picks
some of stats,tracker,horizon,gaps,tune). Writes the printed tables to
research/results/generalisation/planner.md.
"""

from __future__ import annotations

import argparse
import inspect
import math
import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

import cdrloa
from cdrloa.control.rule_based import RuleBasedController
from cdrloa.control.tracker import PathTrackerController
from cdrloa.training.evaluation import run_episode
from cdrloa.util.stats import wilson_interval
from cdrloa.world.layouts import certification_stats, random_scenario
from cdrloa.world.planner import DEFAULT_MARGIN, DEFAULT_MAX_PATH_LENGTH, plan_path
from cdrloa.world.scenario import Obstacle, Scenario
from cdrloa.world.sets import (
    DEFAULT_RANDOM_SEED,
    HELD_OUT_TAG,
    TUNING_TAG,
    parse_scenarios,
    tuning_scenarios,
)

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "research" / "results"
SECTIONS = ("stats", "tracker", "horizon", "gaps", "tune")
# a crowded variant of the generator, where certification has something to reject
CROWDED = {"n_obstacles": (8, 12), "lateral": 6.0, "min_gap": -0.8, "max_tries": 100_000}


@dataclass(frozen=True)
class Outcome:
    """One episode, judged as ``cdrloa.training.evaluation`` does (the start is not judged)."""

    first_reach: int | None  # step of the first entry into the goal disc
    first_collision: int | None  # step of the first entry into a collision disc

    def judged(self, until_goal: bool) -> str:
        """'success', 'collision' or 'timeout', over all steps or up to the first goal entry."""
        reached = self.first_reach is not None
        collided = self.first_collision is not None
        if until_goal and reached and collided:
            collided = self.first_collision <= self.first_reach
        if reached and not collided:
            return "success"
        return "collision" if collided else "timeout"


def fly(env, policy, scenario: Scenario, seed: int) -> Outcome:
    """``cdrloa.training.evaluation.run_episode`` on ``scenario``: every step to the end."""
    result = run_episode(env, policy, seed, scenario=scenario)
    return Outcome(result.first_reach_step, result.first_collision_step)


def rate(k: int, n: int) -> str:
    lo, hi = wilson_interval(k, n)
    return f"{k / n:.3f} [{lo:.3f}, {hi:.3f}]"


# --- 1. certification ------------------------------------------------------------------------


def certification_section(n: int) -> list[str]:
    lines = [
        "## Certification of `random_scenario` draws",
        "",
        f"{n} draws of the stream `[{DEFAULT_RANDOM_SEED}, HELD_OUT_TAG]`: the generator and "
        "arguments whose draws `certified:N` filters (it draws scenario i from a stream "
        f"`[SEED, HELD_OUT_TAG, i]` of its own), max_path_length = "
        f"{DEFAULT_MAX_PATH_LENGTH:g} m; the crowded "
        f"variant is `random_scenario(**{CROWDED})`, {n // 10} draws.",
        "",
        "| generator | margin (m) | certified | rejected | no path | too long | start blocked "
        "| ms / certification (CPU, wall) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for label, kwargs, draws in (("default", {}, n), ("crowded", CROWDED, n // 10)):
        for margin in (0.3, DEFAULT_MARGIN, 0.8):
            rng = np.random.default_rng([DEFAULT_RANDOM_SEED, HELD_OUT_TAG])
            st = certification_stats(rng, draws, margin=margin, **kwargs)
            default = " (default)" if margin == DEFAULT_MARGIN else ""
            lines.append(
                f"| {label} | {margin:g}{default} | {st.certified} | {st.rejection_rate:.2%} "
                f"| {st.no_path} | {st.too_long} | {st.start_blocked} "
                f"| {st.cpu_ms_per_certification:.3f}, {st.ms_per_certification:.3f} |"
            )
    # the spread of one certification's time, default generator and margin
    rng = np.random.default_rng([DEFAULT_RANDOM_SEED, HELD_OUT_TAG])
    scenarios = [random_scenario(rng) for _ in range(min(n, 5000))]
    # wall time includes what other processes on the machine take (it is shared with training)
    wall, cpu = [], []
    for s in scenarios:
        t0, c0 = time.perf_counter(), time.thread_time()
        plan_path(s)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    lines += ["", f"Time per certification (default generator and margin, {len(wall)} scenarios):"]
    for label, times in (("wall", wall), ("CPU", cpu)):
        p50, p99, worst = (1e3 * float(np.percentile(times, q)) for q in (50, 99, 100))
        lines.append(
            f"- {label}: mean {1e3 * np.mean(times):.3f} ms, median {p50:.3f} ms, "
            f"p99 {p99:.3f} ms, max {worst:.3f} ms"
        )
    return lines


# --- 2. the tracker on certified:N ---------------------------------------------------------


def tracker_section(n: int) -> list[str]:
    spec = f"certified:{n}"
    t0 = time.perf_counter()
    scenarios = parse_scenarios(spec)
    built = time.perf_counter() - t0
    lines = [
        f"## Closed loop on `{spec}` (the validator's set, built in {built:.1f} s)",
        "",
        "Success = entered the goal disc and never a collision disc "
        "(`cdrloa.training.evaluation`), over",
        "all 50 steps, and judged up to the first goal entry (a mission that ends at the goal).",
        "Rates with Wilson 95 % intervals.",
        "",
        "| controller | conditions | judged | success | collision | timeout |",
        "|---|---|---|---|---|---|",
    ]
    runs = [
        ("planner + tracker", "paper", False),
        ("planner + tracker", "paper", True),
        ("planner + tracker", "relative", False),
        ("planner + tracker", "relative", True),
        ("rule-based", "relative", False),
        ("rule-based", "relative", True),
    ]
    for name, obs_mode, disturbed in runs:
        env = gym.make(cdrloa.ENV_ID, obs_mode=obs_mode, disturbance=disturbed)
        if name == "rule-based":
            policy = RuleBasedController.from_env(env).predict
        else:
            policy = PathTrackerController.from_env(env).predict
        t0 = time.perf_counter()
        outcomes = [fly(env, policy, s, seed=i) for i, s in enumerate(scenarios)]
        seconds = time.perf_counter() - t0
        env.close()
        conditions = f"{obs_mode} obs, {'disturbed (gain 1)' if disturbed else 'calm'}"
        for until_goal in (False, True):
            verdicts = [o.judged(until_goal) for o in outcomes]
            counts = [verdicts.count(v) for v in ("success", "collision", "timeout")]
            cells = " | ".join(rate(k, len(verdicts)) for k in counts)
            judged = "to first goal entry" if until_goal else "all 50 steps"
            lines.append(f"| {name} | {conditions} | {judged} | {cells} |")
        print(f"  ({name}, {conditions}: {seconds:.1f} s)", flush=True)
    return lines


# --- 3. what the defaults rest on (tuning stream) ------------------------------------------


def horizon_section(n: int) -> list[str]:
    """How far the tracker gets along its plan in one episode, on routes too long to finish;
    and how far it strays from its plan on ordinary certified ones."""
    rng = np.random.default_rng([0, TUNING_TAG, 1])
    long_routes = [
        random_scenario(rng, goal_distance=(26.0, 32.0), n_obstacles=(3, 8), max_tries=10_000)
        for _ in range(n)
    ]
    ordinary = tuning_scenarios(n, 0)
    lines = [
        "## Horizon and tracking error (tuning stream)",
        "",
        f"Reach: progress along the tracker's own plan after 50 steps (25 s from rest) on {n} "
        "routes too long to finish (goals 26-32 m away, 3-8 obstacles), cruise thrust 20 N.",
        f"Deviation: distance from the plan at each step from step 6 (after the turn-in) until "
        f"the goal disc, on {n} certified scenarios of the tuning stream.",
        "",
        "| conditions | reach median (m) | reach p5 (m) | reach min (m) | deviation median (m) "
        "| deviation p95 (m) | deviation max (m) |",
        "|---|---|---|---|---|---|---|",
    ]
    for disturbed in (False, True):
        env = gym.make(cdrloa.ENV_ID, disturbance=disturbed)
        tracker = PathTrackerController.from_env(env, max_path_length=math.inf)
        reach = []
        for i, s in enumerate(long_routes):
            fly(env, tracker.predict, s, seed=i)
            reach.append(tracker.progress)
        tracker = PathTrackerController.from_env(env)
        deviation = []
        for s in ordinary:
            obs, info = env.reset(options={"scenario": s})
            for step in range(1, env.unwrapped.max_steps + 1):
                obs, _, _, _, info = env.step(tracker.predict(obs))
                if info["reached"]:
                    break
                if step >= 6:
                    deviation.append(polyline_distance(env.unwrapped.plant.state[:2], tracker))
        env.close()
        r50, r5, r0 = np.percentile(reach, [50, 5, 0])
        d50, d95, d100 = np.percentile(deviation, [50, 95, 100])
        lines.append(
            f"| {'disturbed (gain 1)' if disturbed else 'calm'} | {r50:.1f} | {r5:.1f} | "
            f"{r0:.1f} | {d50:.2f} | {d95:.2f} | {d100:.2f} |"
        )
    return lines


def polyline_distance(point, tracker: PathTrackerController) -> float:
    pts = tracker.plan.waypoints
    a, d = pts[:-1], np.diff(pts, axis=0)
    t = np.clip(np.einsum("ij,ij->i", point - a, d) / np.maximum((d * d).sum(1), 1e-12), 0, 1)
    return float(np.min(np.hypot(*(a + t[:, None] * d - point).T)))


def gap_wall(width: float, offset: float) -> Scenario:
    """Start (0, 0) heading +x, goal (12, 0), and a wall of overlapping discs across x = 6 with
    one gap of ``width`` m between collision discs, centred at y = ``offset``; going round the
    wall is far longer than an episode."""
    pitch, cd = 2.4, 1.6  # centre spacing < 2 cd: neighbouring collision discs overlap
    ys = [offset + side * (width / 2 + cd + pitch * k) for side in (1, -1) for k in range(8)]
    return Scenario(
        f"gap-{width}", (0.0, 0.0, 0.0), (12.0, 0.0), tuple(Obstacle(6.0, y) for y in ys)
    )


def gaps_section(runs: int) -> list[str]:
    offsets = np.random.default_rng([0, TUNING_TAG, 2]).uniform(-2.5, 2.5, runs)
    widths = (0.4, 0.6, 0.8, 1.0, 1.2, 1.4, 1.6)
    lines = [
        "## Threading a gap (what `DEFAULT_MARGIN` rests on)",
        "",
        f"A wall of discs across the route with one gap, {runs} runs per width (gap centre "
        "uniform in +-2.5 m of the line); the tracker plans with the widest margin that passes. "
        "Success over all 50 steps.",
        "",
        "| gap between collision discs (m) | margin that certifies it | calm | disturbed |",
        "|---|---|---|---|",
    ]
    envs = [gym.make(cdrloa.ENV_ID, disturbance=d) for d in (False, True)]
    trackers = [PathTrackerController.from_env(env) for env in envs]
    for width in widths:
        cells = []
        for env, tracker in zip(envs, trackers, strict=True):
            ok = sum(
                fly(env, tracker.predict, gap_wall(width, o), seed=i).judged(False) == "success"
                for i, o in enumerate(offsets)
            )
            cells.append(rate(ok, runs))
        lines.append(f"| {width:g} | <= {width / 2:g} | {' | '.join(cells)} |")
    for env in envs:
        env.close()
    return lines


def tune_section(n: int) -> list[str]:
    scenarios = tuning_scenarios(n, 0)
    sweep = {
        "lookahead": (1.5, 2.0, 2.5, 3.0),
        "yaw_damping": (0.3, 0.4, 0.5, 0.6),
        "cruise_thrust": (15.0, 20.0, 25.0),
        "turn_thrust": (0.0, 5.0, 10.0),
        "approach_distance": (0.0, 3.0, 4.0, 5.0),
        "hold_thrust": (5.0, 15.0, 30.0),
        "margins": ((DEFAULT_MARGIN,), (0.6, DEFAULT_MARGIN), None),
    }
    lines = [
        "## Tracker tuning sweep (tuning stream, one parameter at a time around the defaults)",
        "",
        f"{n} certified scenarios of `[0, TUNING_TAG]`; success over all 50 steps. "
        "margins None = the default chain.",
        "",
        "| parameter | value | calm | disturbed |",
        "|---|---|---|---|",
    ]
    envs = [gym.make(cdrloa.ENV_ID, disturbance=d) for d in (False, True)]
    defaults = inspect.signature(PathTrackerController).parameters
    flown: dict[tuple, list[str]] = {}  # the cells of each distinct tracker: the default once
    for name, values in sweep.items():
        for value in values:
            changed = value is not None and value != defaults[name].default
            kwargs = {name: value} if changed else {}
            key = tuple(kwargs.items())
            if key not in flown:
                flown[key] = []
                for env in envs:
                    tracker = PathTrackerController.from_env(env, **kwargs)
                    ok = sum(
                        fly(env, tracker.predict, s, seed=i).judged(False) == "success"
                        for i, s in enumerate(scenarios)
                    )
                    flown[key].append(f"{ok / n:.3f}")
            lines.append(f"| {name} | {value} | {' | '.join(flown[key])} |")
    confirm = tuning_scenarios(5 * n, 1)  # a fresh, larger draw of the stream
    cells = []
    for env in envs:
        tracker = PathTrackerController.from_env(env)
        outcomes = [fly(env, tracker.predict, s, seed=i) for i, s in enumerate(confirm)]
        cells.append(rate(sum(o.judged(False) == "success" for o in outcomes), len(confirm)))
        env.close()
    lines += [
        "",
        f"The defaults on {len(confirm)} other scenarios of the stream (`[1, TUNING_TAG]`): "
        f"calm {cells[0]}, disturbed {cells[1]}.",
    ]
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--draws", type=int, default=10_000, help="certification draws")
    parser.add_argument("--episodes", type=int, default=1000, help="certified:N for the loop")
    parser.add_argument("--tuning", type=int, default=200, help="tuning-stream scenarios")
    parser.add_argument("--gap-runs", type=int, default=60)
    parser.add_argument("--sections", default=",".join(SECTIONS))
    parser.add_argument("--out", type=Path, default=RESULTS / "generalisation")
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args()
    chosen = [s.strip() for s in args.sections.split(",") if s.strip()]
    unknown = sorted(set(chosen) - set(SECTIONS))
    if unknown:
        parser.error(f"unknown sections {unknown}; choose from {', '.join(SECTIONS)}")

    build = {
        "stats": lambda: certification_section(args.draws),
        "tracker": lambda: tracker_section(args.episodes),
        "horizon": lambda: horizon_section(args.tuning),
        "gaps": lambda: gaps_section(args.gap_runs),
        "tune": lambda: tune_section(args.tuning),
    }
    lines = [
        "# Certified scenarios: planner and tracker (`python research/planner_ceiling.py`)",
        "",
        f"Defaults: margin {DEFAULT_MARGIN:g} m, max_path_length {DEFAULT_MAX_PATH_LENGTH:g} m "
        "(`cdrloa/world/planner.py`), tracker `cdrloa/control/tracker.py`.",
    ]
    for name in chosen:
        t0 = time.perf_counter()
        section = build[name]()
        section.append(f"\n({name}: {time.perf_counter() - t0:.0f} s)")
        print("\n".join(["", *section]), flush=True)
        lines += ["", *section]
    if not args.no_write:
        args.out.mkdir(parents=True, exist_ok=True)
        path = args.out / "planner.md"
        path.write_text("\n".join(lines) + "\n", encoding="utf-8")
        print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
