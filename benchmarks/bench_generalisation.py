"""Layouts never seen in training: the learned policy, the classical controllers and the planner
ceiling on the same held-out certified random scenarios, calm and with the paper's disturbance.

- the DQN: the `generalise` preset's kept policy (unguided), exported to ONNX and run by
  `cdrloa validate` (onnxruntime in the loop with the vessel FMU; the mission ends at the goal);
  and the Q-mean ensemble of every committed seed's kept and last policies, exported as one
  ONNX network (`cdrloa export seed0 ... seed0/last_policy.pt ...`) and validated the same way
  (the rule chosen on a tuning stream of layouts, `research/results/generalisation/levers.md`);
- the model-predictive controller and the rule-based controller (the policy's own sensors and
  actions) and the planner + tracker (privileged: it plans on the true map and tracks the true
  pose; the ceiling), each in the env with the same episode rules, on the same scenarios.

Run: `python benchmarks/bench_generalisation.py [--preset generalise-long-sonar]` on the runs
committed under research/results/generalisation/PRESET/seed*; the controllers fly the preset's
sensors and actuators (`--baseline-episodes` bounds the slow model-predictive controller's share).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from report import update_section  # noqa: E402

import cdrloa  # noqa: E402
from cdrloa.training.config import resolved  # noqa: E402
from cdrloa.training.evaluation import run_episode  # noqa: E402
from cdrloa.training.presets import preset  # noqa: E402
from cdrloa.util.stats import wilson_interval  # noqa: E402
from cdrloa.world.sets import parse_scenarios  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "research" / "results" / "generalisation"
CONDITIONS = (("calm", 0.0), ("disturbance gain 1", 1.0))  # (label, disturbance gain)


def rate(hits: int, n: int) -> str:
    lo, hi = wilson_interval(hits, n)
    return f"{hits / n:.3f} [{lo:.3f}, {hi:.3f}]"


def row(name: str, success: int, collision: int, n: int, note: str) -> dict:
    return {
        "controller": name,
        "n": n,
        "success": success,
        "collision": collision,
        "timeout": n - success - collision,
        "note": note,
    }


def controller_row(name, make, scenarios, env_kwargs, note) -> dict:
    env = gym.make(cdrloa.ENV_ID, **env_kwargs)
    controller = make(env)
    results = [run_episode(env, controller.predict, 0, scenario=s) for s in scenarios]
    env.close()
    success = sum(r.success for r in results)
    collision = sum(r.collided for r in results)
    return row(name, success, collision, len(results), note)


def dqn_row(name: str, policy: Path, spec: str, gain: float, report: Path, note: str) -> dict:
    from cdrloa.validate.command import validate

    outcome = validate(policy=policy, scenarios=spec, disturbance=gain, report=report, figures=True)
    nominal = outcome.results[0]
    success = sum(e.success for e in nominal.episodes)
    collision = sum(e.collision for e in nominal.episodes)
    return row(name, success, collision, len(nominal.episodes), note)


def learning_curve(runs: list[Path], path: Path) -> str:
    """Validation success over training: median and interquartile band over the seeds."""
    import csv

    from matplotlib.figure import Figure

    from cdrloa.training.rundir import EVALUATIONS, open_log

    curves = []
    for run in runs:
        with open_log(run / EVALUATIONS) as f:  # the plain file or its .gz
            rows = list(csv.DictReader(f))
        curves.append([(int(r["episode"]), float(r["success_rate"])) for r in rows])
    n = min(len(c) for c in curves)
    episodes = [e for e, _ in curves[0][:n]]
    values = np.array([[v for _, v in c[:n]] for c in curves])
    fig = Figure(figsize=(6, 3.5))
    ax = fig.subplots()
    q1, med, q3 = np.percentile(values, [25, 50, 75], axis=0)
    ax.fill_between(episodes, q1, q3, alpha=0.3, label="interquartile band")
    ax.plot(episodes, med, label=f"median of {len(runs)} seed(s)")
    ax.set(xlabel="training episode", ylabel="success on 100 validation layouts", ylim=(0, 1))
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return f"`{path.relative_to(ROOT)}` ({len(runs)} seed(s): {', '.join(r.name for r in runs)})"


def seed_table(runs: list[Path], spec: str) -> list[str]:
    """Every seed's kept policy on the same scenarios, calm and disturbed (torch policy in the
    validator's loop, which is the exported ONNX policy's closed loop), and the median."""
    from cdrloa.validate.command import validate

    lines = [
        "| seed | kept from episode | validation success | calm: success [95 % CI] | "
        "calm: collision | disturbed: success [95 % CI] | disturbed: collision |",
        "|---|---|---|---|---|---|---|",
    ]
    rates = {gain: [] for _, gain in CONDITIONS}  # gain: [(success, collision) per seed]
    for run in runs:
        summary = json.loads((run / "summary.json").read_text())
        cells = []
        for _, gain in CONDITIONS:
            episodes = validate(run=run, scenarios=spec, disturbance=gain).results[0].episodes
            success = sum(e.success for e in episodes)
            collision = sum(e.collision for e in episodes)
            cells += [rate(success, len(episodes)), f"{collision / len(episodes):.3f}"]
            rates[gain].append((success / len(episodes), collision / len(episodes)))
        lines.append(
            f"| {summary['seed']} | {summary['selected_episode']} | "
            f"{summary['selected_selection_success_rate']:.2f} | {' | '.join(cells)} |"
        )
    medians = [f"{m:.3f}" for per_seed in rates.values() for m in np.median(per_seed, axis=0)]
    lines.append(f"| median of {len(runs)} | | | {' | '.join(medians)} |")
    return lines


def seed_of(run: Path) -> int:
    return json.loads((run / "summary.json").read_text())["seed"]


def run_line(run: Path) -> str:
    """What the DQN row's policy is: preset, seed, budget, the episode it was kept from."""
    summary = json.loads((run / "summary.json").read_text())
    return (
        f"DQN: `{summary['name']}` preset, seed {summary['seed']}, {summary['episodes']} "
        f"training episodes ({summary['env_steps']} env steps), no guide; the policy kept "
        f"from episode {summary['selected_episode']} (success "
        f"{summary['selected_selection_success_rate']:.2f} on the 100 validation layouts)."
    )


def ensemble_members(runs: list[Path]) -> list[Path]:
    """Every run's kept policy (the run directory), then every run's last policy."""
    missing = [r for r in runs if not (r / "last_policy.pt").is_file()]
    if missing:
        raise SystemExit(f"{missing[0]} has no last_policy.pt: the ensemble takes every seed's")
    return [*runs, *(r / "last_policy.pt" for r in runs)]


def ensemble_line(members: list[Path]) -> list[str]:
    if not members:
        return []
    listed = " ".join(str(m.relative_to(ROOT)) for m in members)
    return [
        f"Ensemble: one ONNX network whose Q-values are the mean of {len(members)} "
        f"policies', each seed's kept and last (`cdrloa export {listed} --out DIR`); "
        "every committed seed, none picked."
    ]


def table(rows: list[dict]) -> list[str]:
    lines = [
        "| controller | episodes | success [95 % CI] | collision [95 % CI] | timeout | note |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        success, collision = rate(r["success"], r["n"]), rate(r["collision"], r["n"])
        lines.append(
            f"| {r['controller']} | {r['n']} | {success} | {collision} | "
            f"{r['timeout']} | {r['note']} |"
        )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--preset",
        default="generalise",
        choices=("generalise", "generalise-long-sonar"),
        help="the preset whose runs (research/results/generalisation/PRESET/seed*) and sensors "
        "are measured",
    )
    parser.add_argument(
        "--run",
        type=Path,
        help="the run whose kept policy is exported and validated (default: "
        "the preset's lowest seed)",
    )
    parser.add_argument("--scenarios", default="certified:1000")
    parser.add_argument("--baseline-episodes", type=int, default=1000)
    parser.add_argument(
        "--label",
        help="a measurement of its own (e.g. `confirmation` on a fresh "
        "--scenarios stream): NAME-LABEL.md/json, reports under "
        "PRESET/LABEL/",
    )
    parser.add_argument("--no-write", action="store_true", help="do not update BENCHMARKS.md")
    args = parser.parse_args()
    from cdrloa.control.mpc import ModelPredictiveController
    from cdrloa.control.rule_based import RuleBasedController
    from cdrloa.control.tracker import PathTrackerController
    from cdrloa.export import export

    runs_dir = OUT / args.preset
    reports_dir = runs_dir / args.label if args.label else runs_dir
    runs = sorted(runs_dir.glob("seed*"), key=lambda run: int(run.name[4:]))
    if args.run is None and not runs:
        raise SystemExit(
            f"{runs_dir} holds no seed* run; train one with `cdrloa train "
            f"--preset {args.preset} --seed 0 --out {runs_dir}/seed0`"
        )
    run = args.run or runs[0]
    single = export(run, runs_dir / "export", c_code=False, fmu_versions=()).onnx_path
    policies = [(f"DQN, seed {seed_of(run)} (learned, unguided)", "validation", single)]
    members = ensemble_members(runs) if len(runs) > 1 else []
    if members:  # every committed seed, not a choice among them: the test set picks nothing
        ensemble = export(members, runs_dir / "export-ensemble", c_code=False, fmu_versions=())
        seeds = ", ".join(str(seed_of(r)) for r in runs)
        name = f"DQN, Q-mean ensemble of seeds {seeds}, kept + last (learned, unguided)"
        policies.append((name, "validation-ensemble", ensemble.onnx_path))
    scenarios = parse_scenarios(args.scenarios)
    env = resolved(preset(args.preset)).env  # every setting written out, the sonar's included
    sections, data = [], {}
    for label, gain in CONDITIONS:
        kwargs = {**env, "disturbance": gain}
        few = scenarios[: args.baseline_episodes]
        started = time.perf_counter()
        rows = [
            *(
                dqn_row(
                    name,
                    policy,
                    args.scenarios,
                    gain,
                    reports_dir / f"{stem}-gain{gain:g}",
                    "`cdrloa validate`, onnxruntime + vessel FMU",
                )
                for name, stem, policy in policies
            ),
            controller_row(
                "model-predictive (sonar + model)",
                ModelPredictiveController.from_env,
                few,
                kwargs,
                "same sensors and actions",
            ),
            controller_row(
                "rule-based (sonar)",
                RuleBasedController.from_env,
                scenarios,
                kwargs,
                "same sensors and actions",
            ),
            controller_row(
                "planner + tracker (ceiling)",
                PathTrackerController.from_env,
                scenarios,
                kwargs,
                "privileged: true map and pose",
            ),
        ]
        data[label] = rows
        sections += ["", f"### {label} ({time.perf_counter() - started:.0f} s)", "", *table(rows)]
    default = args.preset == "generalise"
    command = (
        "python benchmarks/bench_generalisation.py"
        + ("" if default else f" --preset {args.preset}")
        + (f" --scenarios {args.scenarios} --label {args.label}" if args.label else "")
    )
    lines = [
        f"## Generalisation: layouts never seen (`{command}`)",
        "",
        f"`{args.scenarios}`: held-out random layouts (a stream training and policy selection",
        "never draw from), each certified solvable by the planner. Success = enters the goal",
        "disc before any collision (the mission ends there); Wilson 95 % intervals.",
        f"Sensors: {env['n_beams']} sonar beams reaching {env['sonar_range']:g} m (the paper's "
        "r_d is 3 m).",
        "",
        run_line(run),
        *ensemble_line(members),
        *sections,
    ]
    if runs:
        lines += [
            "",
            "Learning curve: " + learning_curve(runs, reports_dir / "curve.png"),
            "",
            f"### every seed's kept policy on `{args.scenarios}`",
            "",
            *seed_table(runs, args.scenarios),
        ]
    report = "\n".join(lines)
    print(report)
    name = ("generalisation" if default else args.preset) + (f"-{args.label}" if args.label else "")
    (OUT / f"{name}.md").write_text(report + "\n")
    (OUT / f"{name}.json").write_text(json.dumps(data, indent=2) + "\n")
    if not args.no_write:
        update_section(
            "bench_generalisation" if name == "generalisation" else f"bench_{name}", report
        )


if __name__ == "__main__":
    main()
