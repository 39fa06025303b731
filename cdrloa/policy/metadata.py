"""The contract an exported policy carries in its ONNX ``metadata_props``.

Everything a consumer needs to drive ``policy.onnx`` without this package: which sensor values
go in and how they become a frame, how frames are stacked, which actuator command each output
stands for, at what rate, and where the policy came from. Keys are ``cdrloa.<field>``; every
value is JSON text (a string value is a JSON string), so any ONNX tool can read them.

Torch-free: the validator and the onnxruntime policy read it without the training stack.
"""

from __future__ import annotations

import dataclasses
import json
import math
import zipfile
from dataclasses import dataclass, field
from typing import Any

FORMAT = "cdrloa.policy/1"
CONTROLLER_METADATA_RESOURCE = "resources/cdrloa_policy.json"  # inside Controller.fmu
PREFIX = "cdrloa."
STACK_ORDER = "newest_first"
PADDING = "zeros"  # frames before the first observation of an episode
NORMALISATION = "in_graph: (obs - obs_offset) / obs_scale"


class PolicyMetadataError(ValueError):
    """Metadata is missing, malformed, or does not fit what it is used with."""


@dataclass(frozen=True)
class PolicyMetadata:
    obs_mode: str  # "paper" | "relative"
    features: tuple[str, ...]  # frame layout, network input order
    sensors: tuple[str, ...]  # raw sensor values one control step reads, in order
    frames: int  # stack depth: the current frame and frames - 1 previous ones
    sonar_range: float  # r_d [m]
    n_beams: int  # relative mode: sonar beams (0 in paper mode, which has a binary flag)
    beam_angles: tuple[float, ...]  # body-frame beam directions [rad], relative mode
    actions: tuple[tuple[float, float], ...]  # (thrust change sign, rudder sign) per output
    delta_thrust: float  # ΔF_u [N]
    rudder_moment: float  # F_r [N·m]
    thrust_range: tuple[float, float]  # saturation of tau_u [N]
    tau_initial: tuple[float, float]  # (tau_u, tau_r) before the first action
    control_interval: float  # [s] between actions
    reward: str  # reward variant the policy was trained on
    config_sha256: str  # hash of the run's resolved config.toml text
    run_name: str
    versions: dict[str, str] = field(default_factory=dict)
    exporter: str = ""
    # the mission ends on entering the goal disc (trained with terminate_on_goal): validators
    # judge an episode up to that step
    ends_at_goal: bool = False
    stack_order: str = STACK_ORDER
    padding: str = PADDING
    normalisation: str = NORMALISATION
    format: str = FORMAT

    def __post_init__(self) -> None:
        if self.format != FORMAT:
            raise PolicyMetadataError(f"format = {self.format!r}; this reader knows {FORMAT!r}")
        if self.obs_mode not in ("paper", "relative"):
            raise PolicyMetadataError(f"obs_mode = {self.obs_mode!r} must be paper or relative")
        if self.stack_order != STACK_ORDER or self.padding != PADDING:
            raise PolicyMetadataError(
                f"stack_order/padding = {self.stack_order!r}/{self.padding!r}; "
                f"expected {STACK_ORDER!r}/{PADDING!r}"
            )
        if self.frames < 1 or not self.features or not self.sensors or not self.actions:
            raise PolicyMetadataError("frames, features, sensors and actions must be non-empty")
        if self.obs_mode == "relative" and len(self.beam_angles) != self.n_beams:
            raise PolicyMetadataError(
                f"{len(self.beam_angles)} beam_angles for n_beams = {self.n_beams}"
            )
        numbers = (self.sonar_range, self.delta_thrust, self.rudder_moment, self.control_interval)
        if not all(math.isfinite(x) and x > 0 for x in numbers):
            raise PolicyMetadataError(
                "sonar_range, delta_thrust, rudder_moment and control_interval must be positive"
            )
        if not isinstance(self.ends_at_goal, bool):
            raise PolicyMetadataError(f"ends_at_goal = {self.ends_at_goal!r} must be true/false")
        lo, hi = self.thrust_range
        if not lo <= 0.0 <= hi:
            raise PolicyMetadataError(f"thrust_range = {self.thrust_range} must contain 0")

    @property
    def n_actions(self) -> int:
        return len(self.actions)

    @property
    def obs_shape(self) -> tuple[int, int]:
        return (self.frames, len(self.features))

    def to_props(self) -> dict[str, str]:
        """``metadata_props`` entries: ``cdrloa.<field>`` -> JSON text."""
        return {PREFIX + k: json.dumps(v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_props(cls, props: dict[str, str], source: str = "model") -> PolicyMetadata:
        """Reads the entries written by ``to_props``; errors name the source and the key."""
        if PREFIX + "format" not in props:
            raise PolicyMetadataError(
                f"{source} carries no {PREFIX}format metadata: not a policy exported by "
                "`cdrloa export`"
            )
        values: dict[str, Any] = {}
        for f in dataclasses.fields(cls):
            key = PREFIX + f.name
            if key not in props:
                if (
                    f.default is not dataclasses.MISSING
                    or f.default_factory is not dataclasses.MISSING
                ):
                    continue
                raise PolicyMetadataError(f"{source}: metadata key {key!r} is missing")
            try:
                values[f.name] = json.loads(props[key])
            except json.JSONDecodeError as exc:
                raise PolicyMetadataError(
                    f"{source}: metadata {key!r} is not JSON ({exc})"
                ) from None
        try:
            return cls(**_tuples(values))
        except (TypeError, ValueError) as exc:
            raise PolicyMetadataError(f"{source}: {exc}") from None

    def observation_config(self):
        """The ``cdrloa.env.observation.ObservationConfig`` this policy expects."""
        from ..env.observation import ObservationConfig

        return ObservationConfig(
            obs_mode=self.obs_mode,
            history=self.frames - 1,
            sonar_range=self.sonar_range,
            n_beams=self.n_beams if self.obs_mode == "relative" else ObservationConfig.n_beams,
            delta_thrust=self.delta_thrust,
            rudder_moment=self.rudder_moment,
            thrust_range=self.thrust_range,
        )

    def check_matches(self, config, control_interval: float, what: str) -> None:
        """Raise unless an observation config and control interval (e.g. an env's) are the ones
        this policy was exported for; the message lists every difference."""
        mine = self.observation_config()
        diffs = [
            f"{f.name}: {getattr(mine, f.name)!r} in the policy, "
            f"{getattr(config, f.name)!r} in {what}"
            for f in dataclasses.fields(mine)
            if _differs(getattr(mine, f.name), getattr(config, f.name))
            and not (f.name == "n_beams" and self.obs_mode == "paper")
        ]
        if not math.isclose(control_interval, self.control_interval, rel_tol=1e-12):
            diffs.append(
                f"control_interval: {self.control_interval} in the policy, {control_interval} in "
                f"{what}"
            )
        if diffs:
            raise PolicyMetadataError(f"the policy does not fit {what}: " + "; ".join(diffs))


_TUPLE_FIELDS = ("features", "sensors", "beam_angles", "thrust_range", "tau_initial")


def _tuples(values: dict[str, Any]) -> dict[str, Any]:
    out = dict(values)
    for name in _TUPLE_FIELDS:
        if name in out and isinstance(out[name], list):
            out[name] = tuple(out[name])
    if isinstance(out.get("actions"), list):
        out["actions"] = tuple(tuple(a) for a in out["actions"])
    return out


def _differs(a: Any, b: Any) -> bool:
    if isinstance(a, tuple | list) and isinstance(b, tuple | list):
        return len(a) != len(b) or any(_differs(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) or isinstance(b, float):
        return not math.isclose(float(a), float(b), rel_tol=1e-12, abs_tol=0.0)
    return a != b


def read_controller_metadata(fmu_path) -> PolicyMetadata:
    """The metadata a Controller.fmu made by ``cdrloa export`` carries."""
    try:
        with zipfile.ZipFile(fmu_path) as fmu:
            text = fmu.read(CONTROLLER_METADATA_RESOURCE).decode()
    except FileNotFoundError:
        raise PolicyMetadataError(f"{fmu_path}: no such FMU") from None
    except (KeyError, zipfile.BadZipFile, OSError) as exc:
        raise PolicyMetadataError(
            f"{fmu_path}: no {CONTROLLER_METADATA_RESOURCE} ({exc}); not a Controller FMU "
            "exported by `cdrloa export`"
        ) from None
    try:
        props = json.loads(text)
    except json.JSONDecodeError as exc:
        raise PolicyMetadataError(f"{fmu_path}: {CONTROLLER_METADATA_RESOURCE}: {exc}") from None
    if not isinstance(props, dict):
        raise PolicyMetadataError(f"{fmu_path}: {CONTROLLER_METADATA_RESOURCE} is not an object")
    return PolicyMetadata.from_props(props, f"{fmu_path}")
