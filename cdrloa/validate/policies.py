"""The controllers a validation can fly: an exported ``policy.onnx`` (onnxruntime), the torch
policy of a training run (for parity; the only path that imports torch), or a Controller.fmu
(co-simulation, see ``cosim``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..policy.metadata import PolicyMetadata
from ..policy.onnx_policy import OnnxPolicy, PolicyFileError


@dataclass
class LoadedPolicy:
    kind: str  # "onnx" | "torch"
    source: Path
    metadata: PolicyMetadata
    act: object  # (B, frames, features) float32 -> (B,) int64


def onnx_policy(path: str | Path) -> LoadedPolicy:
    """``policy.onnx`` held to the contract: its metadata (``OnnxPolicy`` reads it through the
    schema and the consistency checks, and holds the network's input and output shapes to it),
    finite Q-values on probe observations at load, and in the loop on every observation."""
    policy = OnnxPolicy(path)
    policy.check_q_values()

    def act(obs: np.ndarray) -> np.ndarray:
        q = policy.q_values(obs)
        if not np.isfinite(q).all():
            raise PolicyFileError(
                f"{policy.path}: the network's Q-values are not finite on an observation in the "
                "loop: no greedy action (a policy must give finite Q-values on every observation)"
            )
        return q.argmax(axis=1).astype(np.int64)

    return LoadedPolicy("onnx", Path(path), policy.metadata, act)


def torch_policy(run_dir: str | Path) -> LoadedPolicy:
    from ..export.metadata import metadata_for  # torch, only for this parity path
    from ..export.run import load_run

    run = load_run(run_dir)
    agent = run.agent

    def act(obs: np.ndarray) -> np.ndarray:
        return np.asarray(agent.predict(obs), dtype=np.int64)

    return LoadedPolicy("torch", Path(run_dir), metadata_for(run), act)
