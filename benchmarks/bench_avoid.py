"""The shipped avoidance policy (policies/avoid/) against its targets, beside the classical
controllers, on held-out streams — the table of issue "one deployable avoidance network".

Every row flies the same scenarios:

- the policy: the committed run exported (`cdrloa export`: one network, ONNX + C +
  Controller.fmu) and flown by `cdrloa validate` with the vessel FMU — onnxruntime in the loop
  under the environment's Gauss–Seidel semantics, with a nominal actuation delay where the set
  says so, or Controller.fmu + Sensors.fmu + Vessel.fmu under Jacobi coupling at a
  communication step H, and the same SSP system in libcosim on the first episodes;
- the model-predictive controller (the policy's sensors and actions; under a delay also told
  the delay), the rule-based controller and the privileged planner + tracker (true map and
  pose: the ceiling), in the environment with the same episode rules, the same delay and
  disturbance.

Then the footprint of the export's C in the embedded kit (flash, worst stack), and the share
of layouts with overlapping discs and with the straight start→goal line blocked per set.

Run: `python benchmarks/bench_avoid.py` (about 40 min on 2 cores; `--baseline-episodes 200`
for a quicker look). The streams' seed (`--stream`) must be one nobody looked at while
choosing; the committed table names the seed it used.
"""

from __future__ import annotations

import argparse
import hashlib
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


def policy_run(export_dir: Path, case: Case, gain: float, report: Path):
    """The validator's nominal run (episodes, traces, scenarios) of the exported policy."""
    from cdrloa.validate.command import validate

    common = dict(scenarios=case.spec, disturbance=gain, report=report, figures=False)
    if case.jacobi_step is not None:
        outcome = validate(
            controller_fmu=export_dir / "Controller.fmu",
            order="jacobi",
            step=case.jacobi_step,
            **common,
        )
    else:
        outcome = validate(policy=export_dir / "policy.onnx", actuation_delay=case.delay, **common)
    return outcome.results[0]


def controller_counts(make, scenarios, env_kwargs) -> tuple[int, int, int]:
    env = gym.make(cdrloa.ENV_ID, **env_kwargs)
    controller = make(env)
    results = [run_episode(env, controller.predict, 0, scenario=s) for s in scenarios]
    env.close()
    return len(results), sum(r.success for r in results), sum(r.collided for r in results)


BASELINES = (
    ("model-predictive (sonar + model)", "cdrloa.control.mpc", "ModelPredictiveController"),
    ("rule-based (sonar)", "cdrloa.control.rule_based", "RuleBasedController"),
    ("planner + tracker (privileged ceiling)", "cdrloa.control.tracker", "PathTrackerController"),
)
DELAY_AWARE = "model-predictive, delay-aware (sonar + model + the delay)"


def baselines(case: Case) -> list[tuple[str, str, str, dict]]:
    """(name, module, class, keywords) of the classical controllers a case flies: under a
    delay, the model-predictive controller also as told the delay."""
    rows = [(name, module, cls, {}) for name, module, cls in BASELINES]
    if case.delay:
        mpc = BASELINES[0]
        rows.insert(1, (DELAY_AWARE, mpc[1], mpc[2], {"actuation_delay": case.delay}))
    return rows


def baseline_rows(case: Case, gain: float, env: dict, episodes: int, cache: Path):
    """(name, n, success, collision) of each classical controller on the case's first
    ``episodes`` scenarios, in the env with the case's delay and disturbance; kept in
    ``cache`` (they do not depend on the policy, so a rerun for another policy reuses them;
    a controller added since is flown and added)."""
    import functools
    import importlib

    key = json.dumps([case.spec, gain, case.delay, episodes, env], sort_keys=True, default=str)
    known = json.loads(cache.read_text()) if cache.is_file() else {}
    done = {row[0]: row for row in known.get(key, [])}
    wanted = baselines(case)
    if any(name not in done for name, *_ in wanted):
        scenarios = parse_scenarios(case.spec)[:episodes]
        kwargs = {**env, "disturbance": gain, "actuation_delay": case.delay, "sensor_latency": 0.0}
        for name, module, cls, keywords in wanted:
            if name not in done:
                factory = getattr(importlib.import_module(module), cls).from_env
                make = functools.partial(factory, **keywords)
                done[name] = [name, *controller_counts(make, scenarios, kwargs)]
        known[key] = [done[name] for name, *_ in wanted]
        cache.parent.mkdir(parents=True, exist_ok=True)
        cache.write_text(json.dumps(known, indent=1))
    return [tuple(done[name]) for name, *_ in wanted]


def verdict(n: int, success: int, collision: int, target) -> str:
    if target is None:
        return "measured"
    low, high = target
    ok = success / n >= low and collision / n <= high
    return f"{'meets' if ok else 'MISSES'} ≥ {100 * low:g} % / ≤ {100 * high:g} %"


def libcosim_check(export_dir: Path, run, case: Case, gain: float, episodes: int) -> str:
    """The same SSP system in libcosim as the validator's Jacobi run, first ``episodes``:
    identical actions and commands, states within 1e-9."""
    import tempfile

    import numpy as np

    from cdrloa.cosim.ssp import run_ssp_libcosim, write_ssp
    from cdrloa.fmi.builder import ensure_fmu
    from cdrloa.validate.command import open_fmu_loop

    every = round(0.5 / case.jacobi_step)
    system, _, close = open_fmu_loop(export_dir / "Controller.fmu", ensure_fmu())
    same = 0
    try:
        with tempfile.TemporaryDirectory() as tmp:
            pairs = list(zip(run.scenarios, run.traces, strict=True))[:episodes]
            for i, (scenario, ours) in enumerate(pairs):
                ssp = write_ssp(
                    system,
                    scenario,
                    Path(tmp) / f"{i}.ssp",
                    disturbance_gain=gain,
                    steps=50 * every,
                    h=case.jacobi_step,
                )
                theirs = run_ssp_libcosim(ssp).at_control_instants(every).until(len(ours.actions))
                same += bool(
                    np.array_equal(ours.actions, theirs.actions)
                    and np.array_equal(ours.taus, theirs.taus)
                    and np.max(np.abs(ours.states - theirs.states)) <= 1e-9
                )
    finally:
        close()
    return f"libcosim on the same SSP: identical episodes in {same} of {len(pairs)}"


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
    config = load_config(run / "config.toml")
    kept = summary["selected_evaluation"]
    stages = _stage(summary)
    if summary.get("start_from"):  # a fine-tuning run: say what it started from
        policy = ROOT / summary["start_from"]
        start = policy.parent / "summary.json"
        same = policy.is_file() and _sha256(policy) == summary.get("start_from_sha256")
        if same and start.is_file():
            stages = f"{_stage(json.loads(start.read_text()))}, then from its kept policy {stages}"
        else:
            stages = f"from a policy of SHA-256 {summary.get('start_from_sha256')}, {stages}"
    symmetric = " (port-starboard symmetric)" if config.agent.get("mirror_symmetric") else ""
    return (
        f"Policy: `{run.relative_to(ROOT) if run.is_relative_to(ROOT) else run}`, seed "
        f"{summary['seed']}: {stages}; one network{symmetric}, kept from round {kept['round']} "
        f"(episode {kept['episode']}) of its last stage by its success over "
        f"{len(config.eval_seeds)} validation layouts under every training-evaluation "
        "condition; commands and cost in `policies/avoid/README.md`."
    )


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _stage(summary: dict) -> str:
    dagger = summary["dagger_iterations"]
    return (
        f"{summary['episodes_trained']} training episodes ("
        + (f"{dagger} DAgger iterations, then " if dagger else "")
        + f"{summary['ppo_updates']} PPO updates)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, default=RUN)
    parser.add_argument("--stream", type=int, default=20261224, help="held-out streams' seed")
    parser.add_argument("--baseline-episodes", type=int, default=1000)
    parser.add_argument(
        "--baselines-only",
        action="store_true",
        help="only the classical controllers, into the cache (they need the run's config only)",
    )
    parser.add_argument("--libcosim-episodes", type=int, default=20)
    parser.add_argument("--out", type=Path, default=ROOT / "build" / "bench-avoid")
    parser.add_argument("--reports", type=Path, help="keep the validation reports here")
    parser.add_argument("--no-write", action="store_true", help="do not update BENCHMARKS.md")
    args = parser.parse_args()
    env = load_config(args.run / "config.toml").env
    cache = args.out / "baselines.json"
    if args.baselines_only:
        for case in cases(args.stream):
            for _, gain in GAINS if case.baselines else ():
                baseline_rows(case, gain, env, args.baseline_episodes, cache)
                print(f"baselines: {case.label}, gain {gain:g}", flush=True)
        return
    from cdrloa.export import export

    export_dir = args.out / "export"
    export(args.run, export_dir)
    reports = args.reports or args.out / "reports"
    lines = [
        "| set | controller | conditions | episodes | success [95 % CI] | "
        "collision [95 % CI] | target |",
        "|---|---|---|---|---|---|---|",
    ]
    data, notes = [], []
    for case in cases(args.stream):
        for (label, gain), target in zip(GAINS, case.targets or (None, None), strict=True):
            started = time.perf_counter()
            conditions = label + (f", delay {case.delay:g} s" if case.delay else "")
            run = policy_run(
                export_dir, case, gain, reports / f"{case.spec.replace(':', '-')}-g{gain:g}"
            )
            n, s, c = counts(run.episodes)
            how = "onnxruntime, Gauss–Seidel"
            if case.jacobi_step is not None:
                how = f"Controller.fmu, Jacobi H = {case.jacobi_step:g} s"
                if args.libcosim_episodes:
                    check = libcosim_check(export_dir, run, case, gain, args.libcosim_episodes)
                    how += "; " + check
            lines.append(
                f"| `{case.spec}` | **policy** ({how}) | {conditions} | {n} | {rate(s, n)} | "
                f"{rate(c, n)} | {verdict(n, s, c, target)} |"
            )
            row = dict(set=case.spec, gain=gain, delay=case.delay, jacobi_step=case.jacobi_step)
            data.append({**row, "controller": "policy", "n": n, "success": s, "collision": c})
            policy_success = s / n
            if not case.baselines:
                continue
            for name, n, s, c in baseline_rows(case, gain, env, args.baseline_episodes, cache):
                lines.append(
                    f"| `{case.spec}` | {name} | {conditions} | {n} | {rate(s, n)} | "
                    f"{rate(c, n)} | |"
                )
                data.append({**row, "controller": name, "n": n, "success": s, "collision": c})
                if case.label == "cluttered" and name.startswith("model-predictive"):
                    margin = 100 * (policy_success - s / n)
                    notes.append(
                        f"`{case.spec}`, {label}: the policy's success is {margin:+.1f} points "
                        f"over the model-predictive controller's (target on calm: ≥ +20)."
                    )
            print(f"{case.label}, {label}: {time.perf_counter() - started:.0f} s", flush=True)
    kit_lines, kit = footprint(export_dir, args.out / "kit")
    shares = "; ".join(layout_shares(c.spec) for c in cases(args.stream)[:2])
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
            "intervals. The policy flies on its own sensors (unguided); the planner + tracker "
            f"is privileged. Classical controllers: the first {args.baseline_episodes} "
            "scenarios of each set, in the environment with the same delay and disturbance.",
            "",
            *lines,
            "",
            *notes,
            "",
            *kit_lines,
            "",
            f"Layouts: {shares}.",
        ]
    )
    print(body)
    (args.out / "bench_avoid.json").write_text(json.dumps({"rows": data, "kit": kit}, indent=2))
    if not args.no_write:
        update_section("bench_avoid", body)


if __name__ == "__main__":
    main()
