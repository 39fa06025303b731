"""The ``PolicyMetadata`` of a trained run: its observation, actions, episode, the conditions it
was trained under, and provenance; ``check_metadata`` holds what the export writes to the
contract (a failure there is a bug of the export, not bad input)."""

from __future__ import annotations

import importlib.metadata
from pathlib import Path

import onnx
import torch

from ..env.conditions import Drawn
from ..env.observation import ACTIONS, ObservationConfig
from ..plant.timing import check_delay
from ..policy.contract import FORMAT, TAU_INITIAL
from ..policy.metadata import PolicyMetadata
from ..util import checks
from ..world.layouts import resolve_scenario
from ..world.scenario import GOAL_TOLERANCE, Scenario, ScenarioError
from .errors import ExportError
from .run import TrainedRun

EXPORTER = "torch.onnx.export (TorchScript exporter, dynamo=False), opset 17"


def observation_config(env: dict) -> ObservationConfig:
    return ObservationConfig(
        obs_mode=env["obs_mode"],
        history=env["history"],
        sonar_range=env["sonar_range"],
        n_beams=env["n_beams"],
        delta_thrust=env["delta_thrust"],
        rudder_moment=env["rudder_moment"],
        thrust_range=tuple(env["thrust_range"]),
    )


def metadata_for(run: TrainedRun) -> PolicyMetadata:
    env = run.config.env
    obs = observation_config(env)
    agent_shape = tuple(run.agent.obs_shape)
    if agent_shape != (obs.frames, obs.n_features):
        raise ExportError(
            f"{run.path}: the policy takes observations {agent_shape} but its config describes "
            f"{(obs.frames, obs.n_features)} ({obs.obs_mode} mode, history {obs.history})"
        )
    if run.agent.n_actions != len(ACTIONS):
        raise ExportError(f"{run.path}: {run.agent.n_actions} actions; the action table has 4")
    relative = obs.obs_mode == "relative"
    return PolicyMetadata(
        obs_mode=obs.obs_mode,
        features=tuple(obs.features),
        sensors=tuple(obs.sensor_names),
        frames=obs.frames,
        sonar_range=obs.sonar_range,
        n_beams=obs.n_beams if relative else 0,
        beam_angles=tuple(float(a) for a in obs.beam_angles) if relative else (),
        actions=tuple(tuple(a) for a in ACTIONS),
        delta_thrust=obs.delta_thrust,
        rudder_moment=obs.rudder_moment,
        thrust_range=tuple(float(t) for t in obs.thrust_range),
        tau_initial=TAU_INITIAL,
        control_interval=float(env["control_interval"]),
        episode_steps=int(env["max_steps"]),
        goal_tolerance=_goal_tolerance(run, env.get("scenario", "paper")),
        actuation_delay=_range(run, env, "actuation_delay", check_delay),
        sensor_latency=_range(run, env, "sensor_latency", check_delay),
        disturbance_gain=_range(run, env, "disturbance", _gain),
        reward=str(env["reward"]),
        config_sha256=run.config_sha256,
        run_name=run.config.name + run.policy_note,
        versions={
            "cdrloa": importlib.metadata.version("cdrloa"),
            "torch": torch.__version__,
            "onnx": onnx.__version__,
        },
        exporter=EXPORTER,
        ends_at_goal=bool(env.get("terminate_on_goal", False)),
    )


def check_metadata(metadata: PolicyMetadata) -> PolicyMetadata:
    """Raise unless ``metadata`` keeps the contract (``cdrloa.policy.contract``: the JSON Schema
    and the consistency checks) and reads back as itself. Export builds it from a validated run
    configuration, so a failure is a bug in cdrloa: RuntimeError, not bad input."""
    problem = metadata.contract_problem()
    if problem is None:
        read = PolicyMetadata.from_props(metadata.to_props(), "the export's metadata")
        problem = None if read == metadata else "it does not read back as written"
    if problem:
        raise RuntimeError(
            f"bug: cdrloa export made metadata that breaks its own contract {FORMAT}: {problem}"
        )
    return metadata


def _range(run: TrainedRun, env: dict, key: str, check) -> tuple[float, float]:
    """A condition fixed or drawn per episode (a number or [low, high]) as (low, high); a bad
    value is bad input (the run's config.toml), named."""
    try:
        drawn = Drawn.parse(key, env.get(key, 0.0), check)
    except (TypeError, ValueError) as exc:
        raise ExportError(f"{run.path / 'config.toml'}: env.{key}: {exc}") from None
    return (float(drawn.low), float(drawn.high))


def _gain(name: str, value: object) -> float:
    """The env's disturbance setting: a bool (the paper's gain 1, or 0) or a gain in [0, 100]."""
    if isinstance(value, bool):
        return 1.0 if value else 0.0
    gain = checks.non_negative(name, value)
    if gain > 100.0:
        raise ExportError(f"env.{name} = {value!r} must be a bool or a gain in [0, 100]")
    return gain


def _goal_tolerance(run: TrainedRun, scenario: object) -> float:
    """The goal disc the run trained with: a scenario file's own (the path as configured, else
    relative to the run directory), else the layouts' (2 r_0)."""
    if isinstance(scenario, str) and scenario.lower().endswith((".toml", ".json")):
        path = Path(scenario)
        if not path.is_file() and (run.path / path).is_file():
            path = run.path / path
        try:
            resolved = resolve_scenario(str(path))
        except (ScenarioError, OSError) as exc:
            raise ExportError(
                f"{run.path}: the training scenario {scenario!r} (its goal_tolerance goes into "
                f"the metadata): {exc}"
            ) from None
        if isinstance(resolved, Scenario):
            return float(resolved.goal_tolerance)
    return float(GOAL_TOLERANCE)
