"""Reads a training run directory: its resolved config, the hash of that config, the policy
(the kept ``policy.pt``, or another policy file of the run such as ``last_policy.pt``)."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from ..training.config import ConfigError, TrainConfig, load_config, resolved, to_toml
from ..training.rundir import CONFIG, POLICY
from .errors import ExportError

if TYPE_CHECKING:
    from ..agent import DQN


@dataclass(frozen=True)
class TrainedRun:
    path: Path
    config: TrainConfig  # resolved: every default written out
    config_sha256: str  # of the resolved config's TOML text
    agent: DQN
    policy_path: Path  # the file the agent came from

    @property
    def policy_note(self) -> str:
        """`` (FILE)`` for a policy file other than the kept ``policy.pt``, else empty: the
        config alone does not tell a run's policies apart."""
        return "" if self.policy_path.name == KEPT_POLICY else f" ({self.policy_path.name})"

    @property
    def label(self) -> str:
        """``NAME seed S``, with the policy file when it is not the kept one."""
        return f"{self.config.name} seed {self.config.seed}{self.policy_note}"


KEPT_POLICY = POLICY
# the [env] keys the exported observation is built from (export.metadata.observation_config)
OBSERVATION_KEYS = (
    "obs_mode",
    "history",
    "sonar_range",
    "n_beams",
    "delta_thrust",
    "rudder_moment",
    "thrust_range",
)


def _check_observation(env: dict) -> None:
    """The observation settings of a run's [env] as the export will read them: an edited
    ``obs_mode`` (or another of them) is refused here, naming the file, not deep in the
    export."""
    from ..env.observation import ObservationConfig

    values = {k: env[k] for k in OBSERVATION_KEYS}
    values["thrust_range"] = tuple(values["thrust_range"])
    ObservationConfig(**values)


def load_run(run_dir: str | Path) -> TrainedRun:
    """``run_dir``: a run directory (its kept policy) or a ``.pt`` policy file inside one."""
    path = Path(run_dir)
    policy_name = KEPT_POLICY
    if path.suffix == ".pt":
        if not path.is_file():
            raise ExportError(f"{path}: no such policy file")
        path, policy_name = path.parent, path.name
    if not path.is_dir():
        raise ExportError(f"{path}: no such run directory")
    config_path, policy_path = path / CONFIG, path / policy_name
    for needed in (config_path, policy_path):
        if not needed.is_file():
            raise ExportError(
                f"{path} is not a finished run: {needed.name} is missing (train it with "
                f"`cdrloa train --out {path}`)"
            )
    try:
        config = resolved(load_config(config_path))
        _check_observation(config.env)
    except (ConfigError, OSError, ValueError, TypeError, KeyError) as exc:
        raise ExportError(f"{config_path}: {exc}") from None
    from ..agent import DQN  # torch: loaded when a policy is read, not when export is imported

    try:
        agent = DQN.load(policy_path)
    except Exception as exc:  # torch.load raises many types for a damaged file
        raise ExportError(
            f"{policy_path}: not a readable policy ({type(exc).__name__}: {exc})"
        ) from None
    digest = hashlib.sha256(to_toml(config).encode()).hexdigest()
    return TrainedRun(path, config, digest, agent, policy_path)
