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
import re
import zipfile
from dataclasses import dataclass, field
from typing import Any

from . import contract
from .contract import FORMAT, NORMALISATION, PADDING, PREFIX, STACK_ORDER

CONTROLLER_METADATA_RESOURCE = "resources/cdrloa_policy.json"  # inside Controller.fmu
CONTROLLER_CONFIG_SOURCE = "sources/cdrloa_policy_config.h"  # the compiled policy's constants
_RE_EXPORT = "re-export it with `cdrloa export RUN_DIR --out DIR`"


class PolicyMetadataError(ValueError):
    """Metadata is missing, malformed, or does not fit what it is used with."""


@dataclass(frozen=True)
class PolicyMetadata:
    """The stored fields of the contract (``docs/contract.md``); ``to_props`` adds the fields the
    contract derives from them (sensor and feature definitions, rules, units)."""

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
    episode_steps: int  # T_c: actions per episode (the training horizon)
    goal_tolerance: float  # [m] radius of the goal disc trained with
    actuation_delay: tuple[float, float]  # [s] (low, high) trained under, drawn per episode
    sensor_latency: tuple[float, float]  # [s] (low, high) of the pose sensors' latency
    disturbance_gain: tuple[float, float]  # (low, high) of the vessel FMU's disturbance_gain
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

    def document(self) -> dict[str, Any]:
        """The metadata as the schema sees it: ``cdrloa.<field>`` -> value, the stored fields
        and the derived ones (``contract.derived``)."""
        stored = json.loads(json.dumps(dataclasses.asdict(self)))  # tuples as lists
        angles = tuple(self.beam_angles) if self.obs_mode == "relative" else ()
        derived = contract.derived(self.obs_mode, self.n_beams, angles)
        return {PREFIX + k: v for k, v in {**stored, **derived}.items()}

    def contract_problem(self) -> str | None:
        """The first way this metadata breaks the contract (schema, then consistency), as one
        line naming the field; None when it keeps it."""
        document = self.document()
        return contract.schema_problem(document) or contract.consistency_problem(document)

    @property
    def n_actions(self) -> int:
        return len(self.actions)

    @property
    def obs_shape(self) -> tuple[int, int]:
        return (self.frames, len(self.features))

    def to_props(self) -> dict[str, str]:
        """``metadata_props`` entries: ``cdrloa.<field>`` -> JSON text, every field of the
        contract (stored and derived)."""
        return {k: json.dumps(v) for k, v in self.document().items()}

    @classmethod
    def from_props(cls, props: dict[str, str], source: str = "model") -> PolicyMetadata:
        """Reads ``metadata_props`` (``cdrloa.<field>`` -> JSON text) and holds them to the
        contract: the format version, strict JSON, the JSON Schema, then the consistency of the
        fields with one another and with the contract's definitions. Every error is one line
        naming the source and the field."""
        if PREFIX + "format" not in props:
            raise PolicyMetadataError(
                f"{source} carries no {PREFIX}format metadata: not a policy exported by "
                "`cdrloa export`"
            )
        document: dict[str, Any] = {}
        try:
            version = contract.decode(PREFIX + "format", props[PREFIX + "format"])
            if version != FORMAT:
                older = isinstance(version, str) and re.fullmatch(r"cdrloa\.policy/1", version)
                raise ValueError(
                    f"metadata {PREFIX}format = {json.dumps(version)[:80]}"
                    + (": exported by an older cdrloa" if older else "")
                    + f"; this cdrloa reads {FORMAT} only ({contract.DOCUMENT}): {_RE_EXPORT}"
                )
            for key, text in props.items():
                if key.startswith(PREFIX):
                    document[key] = contract.decode(key, text)
        except ValueError as exc:
            raise PolicyMetadataError(f"{source}: {exc}") from None
        problem = contract.schema_problem(document) or contract.consistency_problem(document)
        if problem:
            raise PolicyMetadataError(f"{source}: {problem} ({FORMAT}, {contract.DOCUMENT})")
        names = {f.name for f in dataclasses.fields(cls)}
        values = {k[len(PREFIX) :]: v for k, v in document.items() if k[len(PREFIX) :] in names}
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


_TUPLE_FIELDS = (
    "features",
    "sensors",
    "beam_angles",
    "thrust_range",
    "tau_initial",
    "actuation_delay",
    "sensor_latency",
    "disturbance_gain",
)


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
    """The metadata a Controller.fmu made by ``cdrloa export`` carries, held to the contract and
    to the policy compiled into the FMU (its ``sources/cdrloa_policy_config.h``): metadata
    that does not describe the FMU's own policy is refused, naming the field."""
    try:
        with zipfile.ZipFile(fmu_path) as fmu:
            text = fmu.read(CONTROLLER_METADATA_RESOURCE).decode()
            try:
                header = fmu.read(CONTROLLER_CONFIG_SOURCE).decode(errors="replace")
            except KeyError:
                header = None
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
    metadata = PolicyMetadata.from_props(props, f"{fmu_path}")
    if header is None:
        raise PolicyMetadataError(
            f"{fmu_path}: no {CONTROLLER_CONFIG_SOURCE}: the metadata cannot be checked against "
            "the compiled policy; use the Controller FMU `cdrloa export` wrote"
        )
    problem = compiled_policy_problem(metadata, header)
    if problem:
        raise PolicyMetadataError(f"{fmu_path}: {problem}")
    return metadata


# cdrloa_policy_config.h's #define -> (metadata field, its value from the metadata)
_COMPILED = {
    "CDRLOA_POLICY_FRAMES": ("frames", lambda m: m.frames),
    "CDRLOA_POLICY_FEATURES": ("features", lambda m: len(m.features)),
    "CDRLOA_POLICY_SENSORS": ("sensors", lambda m: len(m.sensors)),
    "CDRLOA_POLICY_ACTIONS": ("actions", lambda m: m.n_actions),
    "CDRLOA_POLICY_N_BEAMS": ("n_beams", lambda m: m.n_beams),
    "CDRLOA_POLICY_SONAR_RANGE": ("sonar_range", lambda m: m.sonar_range),
    "CDRLOA_POLICY_DELTA_THRUST": ("delta_thrust", lambda m: m.delta_thrust),
    "CDRLOA_POLICY_RUDDER_MOMENT": ("rudder_moment", lambda m: m.rudder_moment),
    "CDRLOA_POLICY_THRUST_MIN": ("thrust_range", lambda m: m.thrust_range[0]),
    "CDRLOA_POLICY_THRUST_MAX": ("thrust_range", lambda m: m.thrust_range[1]),
    "CDRLOA_POLICY_CONTROL_INTERVAL": ("control_interval", lambda m: m.control_interval),
}


def compiled_policy_problem(metadata: PolicyMetadata, header: str) -> str | None:
    """Where ``metadata`` and a generated ``cdrloa_policy_config.h`` (the constants the C was
    compiled with) disagree, as one line naming the metadata field; None when they agree."""
    defines = dict(re.findall(r"^#define (CDRLOA_POLICY_\w+) (.+?)\s*$", header, re.M))
    mode = defines.get("CDRLOA_POLICY_MODE", "").removeprefix("CDRLOA_POLICY_MODE_").lower()
    checks = [("obs_mode", mode, metadata.obs_mode)]
    for name, (key, value) in _COMPILED.items():
        checks.append((key, _c_number(defines.get(name)), float(value(metadata))))
    table = re.findall(
        r"\{(-?[\d.eE+-]+), (-?[\d.eE+-]+)\}", defines.get("CDRLOA_POLICY_ACTION_TABLE", "")
    )
    checks.append(
        ("actions", [[float(a), float(b)] for a, b in table], _as_lists(metadata.actions))
    )
    listed = re.findall(r'^\s*X\("([^"]+)"', header, re.M)
    checks.append(("sensors", listed, list(metadata.sensors)))
    for key, compiled, described in checks:
        if compiled != described:
            return (
                f"metadata {PREFIX}{key} = {json.dumps(described)[:120]} but the FMU's compiled "
                f"policy has {json.dumps(compiled)[:120]} ({CONTROLLER_CONFIG_SOURCE}): the "
                "metadata does not describe this FMU"
            )
    return None


def _c_number(text: str | None) -> float | None:
    try:
        return float(text) if text is not None else None
    except ValueError:
        return None


def _as_lists(pairs) -> list[list[float]]:
    return [[float(a), float(b)] for a, b in pairs]
