"""``cdrloa demo``: the main job on defaults, from the FMU to a validated export."""

from __future__ import annotations

import argparse
from pathlib import Path

from .export import FMI_CHOICES, export_run
from .usage import UsageError


def add_parsers(sub) -> None:
    p = sub.add_parser("demo", help="build the FMU, simulate it, train and compare a controller")
    p.add_argument(
        "--fmi",
        type=int,
        choices=(2, 3),
        default=2,
        help="FMI version of the vessel FMU built for the open-loop part (without --fmu)",
    )
    p.add_argument(
        "--fmu",
        type=Path,
        help="a vessel FMU to use (input; default: the library's own build, made if missing "
        "or older than fmu_build/)",
    )
    p.add_argument("--duration", type=float, default=20.0, help="open-loop simulated seconds")
    p.add_argument("--step", type=float, default=0.5, help="communication step in s")
    p.add_argument("--tau-u", type=float, default=10.0, help="open-loop surge thrust in N")
    p.add_argument("--tau-r", type=float, default=1.0, help="open-loop yaw moment in N.m")
    p.add_argument("--episodes", type=int, default=300, help="training episodes (0: no training)")
    p.add_argument("--out", type=Path, help="training run directory (default runs/demo-TIME)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--no-export", action="store_true", help="skip exporting and validating the policy"
    )
    p.set_defaults(func=_demo)


DEMO_FAMILIES = ("disturbance", "start", "noise", "delay")


def _demo(args: argparse.Namespace) -> int:
    """The main job on defaults: build the FMU, drive it open loop, train the avoidance
    controller on the paper scenario, compare it with the rule-based controller and export it
    (policy.onnx, C, Controller.fmu) and validate the export in closed loop."""
    import time

    from ..fmi.builder import ensure_fmu
    from ..plant.vessel import OUTPUTS, Plant

    if not (args.step > 0 and args.duration >= args.step):
        raise UsageError(f"--step = {args.step} must be positive and at most --duration")
    if args.episodes < 0:
        raise UsageError(f"--episodes = {args.episodes} must be >= 0")
    if args.fmu is not None and not args.fmu.is_file():
        raise UsageError(
            f"--fmu {args.fmu}: no such vessel FMU (build one with `cdrloa build-fmu --out "
            f"{args.fmu}`, or leave --fmu out)"
        )
    fmu = args.fmu if args.fmu is not None else ensure_fmu(args.fmi)
    print(f"vessel FMU: {fmu}")
    steps = round(args.duration / args.step)
    with Plant(fmu, step_size=args.step, parameters={"disturbance_gain": 0.0}) as plant:
        plant.reset()
        for _ in range(steps):
            state = plant.step(args.tau_u, args.tau_r)
        values = ", ".join(f"{n} = {v:.3f}" for n, v in zip(OUTPUTS, state, strict=True))
        print(f"open loop, tau_u = {args.tau_u} N, tau_r = {args.tau_r} N.m, t = {plant.time:g} s:")
        print(f"  final state {values}")
    if args.episodes == 0:
        return 0

    import gymnasium as gym

    from .. import ENV_ID
    from ..agent import DQN
    from ..control.rule_based import RuleBasedController
    from ..env.render import plot_episode
    from ..training.evaluation import run_episode
    from ..training.presets import preset
    from ..training.train import train

    out = args.out or Path("runs") / time.strftime("demo-%Y%m%d-%H%M%S")
    config = preset("paper").replace(episodes=args.episodes)
    print(f"training the DQN on the paper scenario for {args.episodes} episodes -> {out}")
    result = train(config, out, progress=not args.quiet)
    env = gym.make(ENV_ID, **config.env)
    learned = run_episode(env, DQN.load(out / "policy.pt").predict, seed=0, keep_arrays=True)
    rule = run_episode(env, RuleBasedController.from_env(env).predict, seed=0)
    reliable = result.reliable_success_episode
    print(
        f"reliable success after {reliable} episodes (paper: 300)"
        if reliable is not None
        else f"not reliable within {args.episodes} episodes (paper: 300)"
    )
    for name, r in (("DQN", learned), ("rule-based", rule)):
        print(
            f"  {name:>10}: success {r.success}, return {r.episode_return:.0f}, path "
            f"{r.path_length:.1f} m, final distance {r.final_distance:.2f} m"
        )
    inner = env.unwrapped
    figure = plot_episode(
        out / "trajectory.png",
        obstacles=inner.scenario.obstacle_array(),
        goal=inner.scenario.goal,
        goal_tolerance=inner.scenario.goal_tolerance,
        trajectory=learned.trajectory,
        sonar_range=inner.sonar_range,
        title="DQN, paper scenario",
    )
    print(f"trajectory figure: {figure}")
    env.close()
    if args.no_export:
        return 0
    export_run(out, out / "export", c_code=True, fmu_versions=FMI_CHOICES["both"])
    from ..validate.command import validate

    print("validating the exported policy.onnx in closed loop with the vessel FMU")
    outcome = validate(
        policy=out / "export" / "policy.onnx",
        fmu=fmu,
        scenarios="paper",
        disturbance="off",
        families=DEMO_FAMILIES,
        report=out / "validation",
        progress=not args.quiet,
    )
    from ..validate.metrics import counted

    for r in outcome.results:
        s = r.summary
        print(
            f"  {r.label:<16} {counted(s['episodes'], 'episode'):>12}: success "
            f"{s['success']['rate']:.2f},"
            f" collision {s['collision']['rate']:.2f}"
        )
    print(f"validation report: {outcome.report}")
    return 0
