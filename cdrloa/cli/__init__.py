"""The ``cdrloa`` command line: one entry point, one subcommand per job."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..fmi.builder import DEFAULT_OUTPUT, BuildError, BuildOptions, build_fmu


def _build_fmu(args: argparse.Namespace) -> int:
    out = args.out or (DEFAULT_OUTPUT if args.fmi == 2 else DEFAULT_OUTPUT.with_name("Vessel3.fmu"))
    path = build_fmu(out, BuildOptions(fmi_version=args.fmi, sanitize=args.sanitize))
    print(f"built FMI {args.fmi}.0 co-simulation FMU: {path}")
    return 0


DEMO_FAMILIES = ("disturbance", "start", "noise", "delay")


def _demo(args: argparse.Namespace) -> int:
    """The main job on defaults: build the FMU, drive it open loop, train the avoidance
    controller on the paper scenario, compare it with the rule-based controller and export it
    (policy.onnx, C, Controller.fmu) and validate the export in closed loop."""
    import time

    from ..plant.vessel import OUTPUTS, Plant

    if not (args.step > 0 and args.duration >= args.step):
        raise ValueError(f"--step = {args.step} must be positive and at most --duration")
    fmu_path = args.fmu or (
        DEFAULT_OUTPUT if args.fmi == 2 else DEFAULT_OUTPUT.with_name("Vessel3.fmu")
    )
    fmu = build_fmu(fmu_path, BuildOptions(fmi_version=args.fmi))
    print(f"built {fmu}")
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
    print(f"reliable success after {result.reliable_success_episode} episodes (paper: 300)")
    for name, r in (("DQN", learned), ("rule-based", rule)):
        print(
            f"  {name:>10}: success {r.success}, return {r.episode_return:.0f}, path "
            f"{r.path_length:.1f} m, final distance {r.final_distance:.2f} m"
        )
    inner = env.unwrapped
    figure = plot_episode(
        out / "trajectory.png", obstacles=inner.scenario.obstacle_array(),
        goal=inner.scenario.goal, goal_tolerance=inner.scenario.goal_tolerance,
        trajectory=learned.trajectory, sonar_range=inner.sonar_range, title="DQN, paper scenario",
    )  # fmt: skip
    print(f"trajectory figure: {figure}")
    env.close()
    if args.no_export:
        return 0
    _export_run(out, out / "export", c_code=True, fmu_versions=FMI_CHOICES["both"])
    from ..validate.command import validate

    print("validating the exported policy.onnx in closed loop with the vessel FMU")
    outcome = validate(
        policy=out / "export" / "policy.onnx", fmu=fmu, scenarios="paper", disturbance="off",
        families=DEMO_FAMILIES, report=out / "validation", progress=not args.quiet,
    )  # fmt: skip
    for r in outcome.results:
        s = r.summary
        print(f"  {r.label:<16} {s['episodes']:>3} episodes: success {s['success']['rate']:.2f},"
              f" collision {s['collision']['rate']:.2f}")  # fmt: skip
    print(f"validation report: {outcome.report}")
    return 0


def _train(args: argparse.Namespace) -> int:
    from ..training.config import load_config
    from ..training.presets import preset
    from ..training.train import train

    config = load_config(args.config) if args.config else preset(args.preset)
    changes = {k: v for k, v in (("episodes", args.episodes), ("seed", args.seed)) if v is not None}
    config = config.replace(**changes) if changes else config
    out = args.out or Path("runs") / f"{config.name}-seed{config.seed}"
    result = train(config, out, resume=args.resume, progress=not args.quiet)
    print(
        f"run {result.run_dir}: first success at episode {result.first_success_episode}, "
        f"reliable success at episode {result.reliable_success_episode}, "
        f"final greedy success rate {result.final_success_rate:.2f}"
    )
    return 0


def _reproduce(args: argparse.Namespace) -> int:
    from ..experiments.reproduce import LEARNERS, reproduce
    from ..training.config import ConfigError

    flags = (("--seeds", args.seeds), ("--workers", args.workers), ("--learners", args.learners))
    for flag, value in flags:
        if value is not None and value < 1:
            raise ConfigError(f"{flag} = {value} must be at least 1")
    seeds = list(range(args.seeds))
    workers = args.workers or (2 if args.backend == "local" else None)
    reproduce(args.out, seeds, args.calm_episodes, args.disturbed_episodes, workers,
              args.backend, unguided=args.unguided, learners=args.learners or LEARNERS)  # fmt: skip
    print(f"results: {args.out / 'results.md'}, figures in {args.out / 'figures'}")
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from ..experiments.sweep import load_sweep, run_sweep

    sweep = load_sweep(args.sweep_file)
    out = args.out or Path("runs") / "sweeps" / sweep.name
    outcome = run_sweep(sweep, out, backend=args.backend, workers=args.workers,
                        progress=not args.quiet)  # fmt: skip
    for row in outcome.ranking[:5]:
        validation = (f", validation success {row['validation_success']:.3f}"
                      if sweep.validation is not None else "")  # fmt: skip
        print(f"#{row['rank']} {row['configuration']} ({row['finished']}/{row['seeds']} seeds): "
              f"reliable success median {row['reliable_success_median']:g}, final success rate "
              f"{row['final_success_rate']:.2f}{validation}")  # fmt: skip
    print(f"summary: {out / 'summary.md'} ({len(outcome.results)} trials)")
    for trial, result in outcome.failed:
        print(f"cdrloa sweep: trial {trial.id} failed: {result['error']}", file=sys.stderr)
    return 1 if outcome.failed else 0


FMI_CHOICES = {"2": (2,), "3": (3,), "both": (2, 3), "none": ()}


def _export(args: argparse.Namespace) -> int:
    return _export_run(args.run_dir, args.out, not args.no_c, FMI_CHOICES[args.fmi])


def _export_run(
    run_dir: Path | list[Path], out: Path, c_code: bool, fmu_versions: tuple[int, ...]
) -> int:
    """Exports a run (or several, as their ensemble) and says what was written (the export
    command and the demo)."""
    from ..export import export

    result = export(run_dir, out, c_code=c_code, fmu_versions=fmu_versions)
    if len(result.members) > 1:
        print(f"{result.metadata.run_name}: one network, the mean of the members' Q-values")
    print(f"policy.onnx: {result.onnx_path} (torch vs onnxruntime: max relative difference "
          f"{result.self_check_max_rel:.2g})")  # fmt: skip
    if result.c is not None:
        print(f"C: {result.c.directory} (network {result.c.network_symbol}; emx-onnx-cgen verify "
              f"OK, max ULP {result.c.verify_max_ulp})")  # fmt: skip
    for version, path in result.fmus.items():
        print(f"controller FMU (FMI {version}.0): {path}")
    print(f"manifest (files, hashes, checks): {result.out_dir / 'export.json'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cdrloa",
        description="Concise deep RL obstacle avoidance for underactuated marine vessels.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("build-fmu", help="build the vessel co-simulation FMU from fmu_build/")
    p.add_argument("--fmi", type=int, choices=(2, 3), default=2, help="FMI version (default 2)")
    p.add_argument("--out", type=Path, help="output path (default build/Vessel.fmu)")
    p.add_argument("--sanitize", action="store_true", help="instrument with ASan + UBSan")
    p.set_defaults(func=_build_fmu)

    p = sub.add_parser("demo", help="build the FMU, simulate it, train and compare a controller")
    p.add_argument(
        "--fmi", type=int, choices=(2, 3), default=2, help="FMI version of the open-loop part"
    )
    p.add_argument("--fmu", type=Path, help="where to build the FMU (default build/Vessel.fmu)")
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

    from ..training.presets import PRESETS

    p = sub.add_parser("train", help="train the DQN avoidance controller")
    source = p.add_mutually_exclusive_group()
    source.add_argument("--preset", choices=sorted(PRESETS), default="paper")
    source.add_argument("--config", type=Path, help="a TOML run configuration")
    p.add_argument("--episodes", type=int, help="override the number of episodes")
    p.add_argument("--seed", type=int, help="override the seed")
    p.add_argument("--out", type=Path, help="run directory (default runs/NAME-seedS)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_train)

    p = sub.add_parser("reproduce", help="re-run the paper's section 5 experiments")
    p.add_argument("--out", type=Path, default=Path("results") / "reproduction")
    p.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 per experiment")
    p.add_argument("--calm-episodes", type=int, default=300)
    p.add_argument("--disturbed-episodes", type=int, default=1000)
    p.add_argument("--workers", type=int,
                   help="training runs at once (default 2; ray: the cluster's CPUs)")  # fmt: skip
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local process pool, or Ray tasks (RAY_ADDRESS: a cluster)")  # fmt: skip
    p.add_argument("--unguided", action="store_true",
                   help="explore without the rule-based guide (paper-unguided preset)")  # fmt: skip
    p.add_argument("--learners", type=int,
                   help="learners per seed at most: a fresh one while none has kept a verified "
                        "policy (default 3; 1: no restarts)")  # fmt: skip
    p.set_defaults(func=_reproduce)

    p = sub.add_parser("sweep", help="grid or random search over config keys x seeds")
    p.add_argument("sweep_file", type=Path, help="a sweep TOML file (see cdrloa.experiments.sweep)")
    p.add_argument("--out", type=Path, help="output directory (default runs/sweeps/NAME)")
    p.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="local process pool, or a Ray Tune grid (RAY_ADDRESS: a cluster)",
    )
    p.add_argument("--workers", type=int,
                   help="trials at once (default: one per core; ray: cluster CPUs)")  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_sweep)

    p = sub.add_parser(
        "export", help="export a trained run: policy.onnx, generated C, Controller.fmu"
    )
    p.add_argument(
        "run_dir", type=Path, nargs="+",
        help="a finished run (config.toml + policy.pt), or a .pt policy file in one "
             "(e.g. RUN/last_policy.pt); several: their Q-mean ensemble",
    )  # fmt: skip
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument(
        "--fmi", choices=tuple(FMI_CHOICES), default="both",
        help="controller FMU versions: Controller.fmu (2.0), Controller3.fmu (3.0)",
    )  # fmt: skip
    p.add_argument("--no-c", action="store_true", help="only policy.onnx (implies --fmi none)")
    p.set_defaults(func=_export)

    from .ssp import add_export_ssp_parser
    from .validate import add_validate_parser

    add_validate_parser(sub)
    add_export_ssp_parser(sub)
    return parser


# Errors that mean the user's input is unusable: exit status 2, as argparse uses. Each is named
# by the module that defines it (tests/test_cli.py checks), see _bad_input_errors.
BAD_INPUT_ERRORS = (
    ("cdrloa.export.errors", "ExportError"), ("cdrloa.fmi.errors", "FMUFileError"),
    ("cdrloa.policy.onnx_policy", "PolicyFileError"),
    ("cdrloa.policy.onnx_policy", "PolicyInputError"),
    ("cdrloa.policy.metadata", "PolicyMetadataError"), ("cdrloa.world.scenario", "ScenarioError"),
    ("cdrloa.validate.command", "ValidationInputError"), ("cdrloa.cosim.master", "CosimError"),
    ("cdrloa.cosim.ssp", "SSPError"), ("cdrloa.training.config", "ConfigError"),
    ("cdrloa.agent.dqn", "CheckpointError"), ("cdrloa.training.rundir", "RunDirectoryError"),
    ("cdrloa.backend", "BackendError"),
)  # fmt: skip


def _bad_input_errors() -> tuple[type[Exception], ...]:
    """The classes of BAD_INPUT_ERRORS whose modules are imported: an exception can only come
    from a module that ran, and importing the others (torch among them) would take seconds on
    the way out of a light command such as a failing ``cdrloa build-fmu``."""
    return tuple(getattr(sys.modules[module], name) for module, name in BAD_INPUT_ERRORS
                 if module in sys.modules)  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "no_c", False):
        args.fmi = "none"
    try:
        return args.func(args)
    except _bad_input_errors() as exc:
        print(f"cdrloa {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except (BuildError, OSError, ValueError, RuntimeError, ArithmeticError) as exc:
        print(f"cdrloa {args.command}: error: {exc}", file=sys.stderr)
        return 1
