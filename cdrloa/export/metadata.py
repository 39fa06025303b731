"""The ``PolicyMetadata`` of a trained run: its observation, actions and provenance."""

from __future__ import annotations

import importlib.metadata

import onnx
import torch

from ..env.observation import ACTIONS, ObservationConfig
from ..policy.metadata import PolicyMetadata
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
        tau_initial=(0.0, 0.0),
        control_interval=float(env["control_interval"]),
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
