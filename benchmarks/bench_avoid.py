"""The shipped avoidance policy (policies/avoid/) against its targets, beside the classical
controllers, on held-out streams — the table of issue "one deployable avoidance network".

Every row flies the same scenarios:

- the policy: the committed run exported (`cdrloa export`: one network, ONNX + C +
  Controller.fmu) and flown by `cdrloa validate` with the vessel FMU — onnxruntime in the loop
  under the environment's Gauss–Seidel semantics, with a nominal actuation delay where the set
  says so, or Controller.fmu + Sensors.fmu + Vessel.fmu under Jacobi coupling at a
  communication step H, and the same SSP system in libcosim on the first episodes;
- the model-predictive controller (the policy's sensors and actions), the rule-based
  controller and the privileged planner + tracker (true map and pose: the ceiling), in the
  environment with the same episode rules, the same delay and disturbance.

Then the footprint of the export's C in the embedded kit (flash, worst stack), and the share
of layouts with overlapping discs and with the straight start→goal line blocked per set.

Run: `python benchmarks/bench_avoid.py` (about 40 min on 2 cores; `--baseline-episodes 200`
for a quicker look). The streams' seed (`--stream`) must be one nobody looked at while
choosing; the committed table names the seed it used.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym

sys.path.insert(0, str(Path(__file__).parent))
from report import update_section  # noqa: E402

import cdrloa  # noqa: E402
from cdrloa.training.config import load_config  # noqa: E402
from cdrloa.training.evaluation import run_episode  # noqa: E402
from cdrloa.util.stats import wilson_interval  # noqa: E402
from cdrloa.world.layouts import discs_overlap, line_blocked  # noqa: E402
from cdrloa.world.sets import parse_scenarios  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
RUN = ROOT / "policies" / "avoid"
GAINS = (("calm", 0.0), ("disturbance gain 1", 1.0))
FLASH_LIMIT, STACK_LIMIT = 128 * 1024, 12 * 1024  # the kit budget


@dataclass(frozen=True)
class Case:
    """One row group of the table: a set, how the policy is flown, its targets per gain."""

    label: str
    spec: str  # --scenarios
    delay: float = 0.0  # nominal actuation delay, s
    jacobi_step: float | None = None  # Controller.fmu under Jacobi at this H
    targets: tuple = ()  # per gain: (min success, max collision) or None (measured)
    baselines: bool = True


def cases(stream: int) -> list[Case]:
    return [
        Case("certified", f"certified:1000:{stream}", targets=((0.98, 0.01), (0.97, 0.02))),
        Case("cluttered", f"cluttered:1000:{stream}", targets=((0.90, 0.05), (0.88, 0.06))),
        Case(
            "certified, 0.5 s actuation delay",
            f"certified:500:{stream + 1}",
            delay=0.5,
            targets=((0.95, 0.03), None),
        ),
        Case(
            "certified, Controller.fmu, Jacobi H = 0.1 s",
            f"certified:500:{stream + 2}",
            jacobi_step=0.1,
            targets=((0.95, 0.03), None),
            baselines=False,
        ),
        Case(
            "certified, Controller.fmu, Jacobi H = 0.5 s",
            f"certified:500:{stream + 3}",
            jacobi_step=0.5,
            baselines=False,
        ),
        Case("paper scenario", "paper"),
    ]


def rate(hits: int, n: int) -> str:
    lo, hi = wilson_interval(hits, n)
    return f"{100 * hits / n:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]"


def counts(episodes) -> tuple[int, int, int]:
    n = len(episodes)
    success = sum(bool(e.success) for e in episodes)
    collision = sum(bool(e.collision) for e in episodes)
    return n, success, collision


def policy_episodes(export_dir: Path, case: Case, gain: float, report: Path):
    from cdrloa.validate.command import validate

    common = dict(scenarios=case.spec, disturbance=gain, report=report, figures=True)
    if case.jacobi_step is not None:
        outcome = validate(
            controller_fmu=export_dir / "Controller.fmu",
            order="jacobi",
            step=case.jacobi_step,
            **common,
        )
    else:
        outcome = validate(policy=export_dir / "policy.onnx", actuation_delay=case.delay, **common)
    return outcome.results[0].episodes


def controller_counts(make, scenarios, env_kwargs) -> tuple[int, int, int]:
    env = gym.make(cdrloa.ENV_ID, **env_kwargs)
    controller = make(env)
    results = [run_episode(env, controller.predict, 0, scenario=s) for s in scenarios]
    env.close()
    return len(results), sum(r.success for r in results), sum(r.collided for r in results)


def verdict(n: int, success: int, collision: int, target) -> str:
    if target is None:
        return "measured"
    low, high = target
    ok = success / n >= low and collision / n <= high
    return f"{'meets' if ok else 'MISSES'} ≥ {100 * low:g} % / ≤ {100 * high:g} %"


def libcosim_check(export_dir: Path, case: Case, gain: float, episodes: int) -> str:
    """Our Jacobi master against libcosim on the same SSP, first ``episodes`` scenarios."""
    from cdrloa.cosim.libcosim_check import compare_with_libcosim

    scenarios = parse_scenarios(case.spec)[:episodes]
    same = compare_with_libcosim(
        export_dir / "Controller.fmu", scenarios, disturbance=gain, step=case.jacobi_step
    )
    return f"libcosim: identical episodes in {sum(same)} of {len(same)}"


def layout_shares(spec: str) -> str:
    layouts = parse_scenarios(spec)
    overlap = sum(discs_overlap(s) for s in layouts) / len(layouts)
    blocked = sum(line_blocked(s) for s in layouts) / len(layouts)
    return f"`{spec}`: {100 * overlap:.1f} % with overlapping discs, {100 * blocked:.1f} % blocked"


def footprint(export_dir: Path, build: Path) -> tuple[list[str], dict]:
    from cdrloa.export.footprint import kit_footprint
    from cdrloa.export.pil import build_image

    figures = kit_footprint(build_image(export_dir / "c", build, lanes=1))
    flash, stack = figures.policy_flash, figures.policy_stack
    lines = [
        f"Footprint in the embedded kit (mps2-an386 image, -O2, newlib-nano): network + runtime "
        f"**{flash / 1024:.1f} KiB** flash (limit {FLASH_LIMIT // 1024} KiB: "
        f"{'fits' if flash <= FLASH_LIMIT else 'DOES NOT FIT'}), worst call-chain stack of "
        f"`cdrloa_policy_step` **{stack / 1024:.1f} KiB** (limit {STACK_LIMIT // 1024} KiB: "
        f"{'fits' if stack <= STACK_LIMIT else 'DOES NOT FIT'}; the image reserves "
        f"{figures.stack_reserved / 1024:.0f} KiB)."
    ]
    return lines, figures.as_dict()


def training_line(run: Path) -> str:
    summary = json.loads((run / "summary.json").read_text())
    kept = summary["selected_evaluation"]
    return (
        f"Policy: `policies/avoid` (`cdrloa train --preset avoid`, seed {summary['seed']}): "
        f"{summary['episodes_trained']} training episodes ({summary['dagger_iterations']} "
        f"DAgger iterations, then {summary['ppo_updates']} PPO updates); one network, kept "
        f"from the {kept['stage']} stage's round {kept['round']} (episode {kept['episode']}) by "
        f"its success over the 100 validation layouts under every training-evaluation "
        f"condition; cost in `policies/avoid/README.md`."
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, default=RUN)
    parser.add_argument("--stream", type=int, default=20261224, help="held-out streams' seed")
    parser.add_argument("--baseline-episodes", type=int, default=1000)
    parser.add_argument("--libcosim-episodes", type=int, default=20)
    parser.add_argument("--out", type=Path, default=ROOT / "build" / "bench-avoid")
    parser.add_argument("--reports", type=Path, help="keep the validation reports here")
    parser.add_argument("--no-write", action="store_true", help="do not update BENCHMARKS.md")
    args = parser.parse_args()
    from cdrloa.control.mpc import ModelPredictiveController
    from cdrloa.control.rule_based import RuleBasedController
    from cdrloa.control.tracker import PathTrackerController
    from cdrloa.export import export

    export_dir = args.out / "export"
    export(args.run, export_dir)
    reports = args.reports or args.out / "reports"
    env = load_config(args.run / "config.toml").env
    baselines = (
        ("model-predictive (sonar + model)", ModelPredictiveController.from_env),
        ("rule-based (sonar)", RuleBasedController.from_env),
        ("planner + tracker (privileged ceiling)", PathTrackerController.from_env),
    )
    header = (
        "| set | controller | conditions | episodes | success [95 % CI] | "
        "collision [95 % CI] | target |"
    )
    lines = [header, "|---|---|---|---|---|---|---|"]
    data = []
    for case in cases(args.stream):
        for (label, gain), target in zip(GAINS, case.targets or (None, None), strict=True):
            started = time.perf_counter()
            conditions = label + (f", delay {case.delay:g} s" if case.delay else "")
            episodes = policy_episodes(
                export_dir, case, gain, reports / f"{case.spec.replace(':', '-')}-g{gain:g}"
            )
            n, s, c = counts(episodes)
            how = "onnxruntime, Gauss–Seidel"
            if case.jacobi_step is not None:
                how = f"Controller.fmu, Jacobi H = {case.jacobi_step:g} s"
                if args.libcosim_episodes:
                    how += "; " + libcosim_check(export_dir, case, gain, args.libcosim_episodes)
            lines.append(
                f"| `{case.spec}` | **policy** ({how}) | {conditions} | {n} | {rate(s, n)} | "
                f"{rate(c, n)} | {verdict(n, s, c, target)} |"
            )
            data.append(
                dict(
                    set=case.spec,
                    controller="policy",
                    gain=gain,
                    n=n,
                    success=s,
                    collision=c,
                    delay=case.delay,
                    jacobi_step=case.jacobi_step,
                )
            )
            if not case.baselines:
                continue
            scenarios = parse_scenarios(case.spec)[: args.baseline_episodes]
            kwargs = {
                **env,
                "disturbance": gain,
                "actuation_delay": case.delay,
                "sensor_latency": 0.0,
            }
            for name, make in baselines:
                n, s, c = controller_counts(make, scenarios, kwargs)
                lines.append(
                    f"| `{case.spec}` | {name} | {conditions} | {n} | {rate(s, n)} | "
                    f"{rate(c, n)} | |"
                )
                data.append(
                    dict(
                        set=case.spec,
                        controller=name,
                        gain=gain,
                        n=n,
                        success=s,
                        collision=c,
                        delay=case.delay,
                        jacobi_step=None,
                    )
                )
            print(f"{case.label}, {label}: {time.perf_counter() - started:.0f} s", flush=True)
    kit_lines, kit = footprint(export_dir, args.out / "kit")
    body = "\n".join(
        [
            "## The shipped avoidance policy on held-out streams "
            "(`python benchmarks/bench_avoid.py`)",
            "",
            training_line(args.run),
            "",
            f"Held-out streams of seed {args.stream} (and the next three), drawn by "
            "`--scenarios` from streams training and its validation never use; nothing was "
            "chosen on them. Success = the goal disc reached before any contact; Wilson 95 % "
            "intervals. The policy is unguided at run time (its sensors only); the "
            "planner + tracker is privileged.",
            "",
            *lines,
            "",
            *kit_lines,
            "",
            "Layouts: " + "; ".join(layout_shares(c.spec) for c in cases(args.stream)[:2]) + ".",
        ]
    )
    print(body)
    (args.out / "bench_avoid.json").write_text(json.dumps({"rows": data, "kit": kit}, indent=2))
    if not args.no_write:
        update_section("bench_avoid", body)


if __name__ == "__main__":
    main()
