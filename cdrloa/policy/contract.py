"""The policy contract, version 2 (``cdrloa.policy/2``), as data: what every sensor is, how each
network feature is computed from the sensors, the rules of the action table and of the
episode, and the units, exactly as ``docs/contract.md`` specifies them and the JSON Schema
``schema/policy-metadata.schema.json`` (shipped in the package) checks them.

``PolicyMetadata`` (``metadata.py``) writes these definitions into ``policy.onnx`` next to its own
fields and checks on reading that they are the ones below; nothing here raises: the checks return
the first problem as ``(key, message)`` and the caller raises its own error.

Torch-free and gymnasium-free; ``jsonschema`` is imported when a document is checked.
"""

from __future__ import annotations

import json
import math
from functools import cache
from importlib import resources
from typing import Any

import numpy as np

from ..env.observation import (
    ACTIONS,
    PAPER_FEATURES,
    PAPER_SENSORS,
    RELATIVE_FEATURES,
    RELATIVE_SENSORS,
)

CONTRACT_VERSION = 2
FORMAT = f"cdrloa.policy/{CONTRACT_VERSION}"
PREFIX = "cdrloa."
SCHEMA_RESOURCE = "schema/policy-metadata.schema.json"  # inside the cdrloa.policy package
DOCUMENT = "docs/contract.md"

# --- the rules, each an identifier a consumer checks before driving the policy ---------------

STACK_ORDER = "newest_first"  # row 0 of the network input is the current frame
PADDING = "zeros"  # rows before the first frame of an episode
NORMALISATION = "in_graph: (obs - obs_offset) / obs_scale"  # nothing to do outside the graph
GREEDY = "argmax_first"  # the action is the first index of the largest Q-value
THRUST_RULE = "integrate_saturate"  # tau_u = clip(tau_u_prev + s_u * delta_thrust, thrust_range)
RUDDER_RULE = "set"  # tau_r = s_r * rudder_moment, whatever came before
PREVIOUS_COMMAND = "commanded"  # tau_*_prev: issued at the previous instant, not the one acting
JUDGED_AT = "control_instants"  # outcomes at t_k = k * control_interval, k = 1 .. episode_steps
COLLISION_FACTOR = 2.0  # a collision: vessel centre within 2 r_0 of an obstacle centre (eq. 29)
TAU_INITIAL = (0.0, 0.0)  # (tau_u [N], tau_r [N·m]) before the first command

RULES: dict[str, Any] = {
    "stack_order": STACK_ORDER,
    "padding": PADDING,
    "normalisation": NORMALISATION,
    "greedy": GREEDY,
    "thrust_rule": THRUST_RULE,
    "rudder_rule": RUDDER_RULE,
    "previous_command": PREVIOUS_COMMAND,
    "judged_at": JUDGED_AT,
    "collision_factor": COLLISION_FACTOR,
}

# the unit of every numeric field ("1": a pure number); sensors and features carry their own
UNITS: dict[str, Any] = {
    "frames": "1",
    "sonar_range": "m",
    "n_beams": "1",
    "beam_angles": "rad",
    "actions": "1",
    "delta_thrust": "N",
    "rudder_moment": "N.m",
    "thrust_range": "N",
    "tau_initial": ["N", "N.m"],
    "control_interval": "s",
    "episode_steps": "1",
    "goal_tolerance": "m",
    "collision_factor": "1",
    "actuation_delay": "s",
    "sensor_latency": "s",
    "disturbance_gain": "1",
}

# --- the sensors --------------------------------------------------------------------------------

# quantity: how a sensor is obtained. "vessel_output": the vessel FMU's output of the same name;
# "sonar_flag", "goal_distance", "goal_bearing", "beam_range": geometry of the sensed pose.
# sampled: "pose" - from the position and heading, sensor_latency s late; "current": at t_k.
_SENSORS: dict[str, tuple[str, str, str, str]] = {  # name: (unit, quantity, sampled, definition)
    "sigma": (
        "1",
        "sonar_flag",
        "pose",
        "1 when the surface of some obstacle is closer than sonar_range to the vessel centre "
        "(centre distance - obstacle radius < sonar_range), else 0",
    ),
    "u": (
        "m/s",
        "vessel_output",
        "current",
        "surge velocity, along the bow (body x axis); the vessel FMU output u",
    ),
    "v": (
        "m/s",
        "vessel_output",
        "current",
        "sway velocity, along body y: 90 degrees counter-clockwise from the bow (to port); the "
        "vessel FMU output v",
    ),
    "r": (
        "rad/s",
        "vessel_output",
        "current",
        "yaw rate d(psi)/dt, counter-clockwise positive (bow turning to port); the vessel FMU "
        "output r",
    ),
    "x": (
        "m",
        "vessel_output",
        "pose",
        "earth-fixed x of the vessel centre; the vessel FMU output x",
    ),
    "y": (
        "m",
        "vessel_output",
        "pose",
        "earth-fixed y of the vessel centre (the y axis is 90 degrees counter-clockwise from x); "
        "the vessel FMU output y",
    ),
    "psi": (
        "rad",
        "vessel_output",
        "pose",
        "heading: the bow's direction counter-clockwise from the earth-fixed x axis, on any "
        "branch (not wrapped); the vessel FMU output psi",
    ),
    "goal_distance": (
        "m",
        "goal_distance",
        "pose",
        "hypot(goal_x - x, goal_y - y): from the vessel centre to the goal point",
    ),
    "goal_bearing": (
        "rad",
        "goal_bearing",
        "pose",
        "atan2(goal_y - y, goal_x - x) - psi, not wrapped: the goal's direction counter-clockwise "
        "from the bow (positive: the goal lies to port)",
    ),
}
_RANGE = (
    "distance from the vessel centre along the ray at body angle beam_angles[{k}] = {angle!r} "
    "rad (earth-fixed direction psi + beam_angles[{k}]) to the first obstacle surface the ray "
    "meets, capped at sonar_range (sonar_range: no surface within reach; 0 with the centre "
    "inside an obstacle)"
)


def sensor_names(obs_mode: str, n_beams: int) -> tuple[str, ...]:
    if obs_mode == "paper":
        return PAPER_SENSORS
    return (*RELATIVE_SENSORS, *(f"range_{k}" for k in range(n_beams)))


def feature_names(obs_mode: str, n_beams: int) -> tuple[str, ...]:
    if obs_mode == "paper":
        return PAPER_FEATURES
    return (*RELATIVE_FEATURES, *(f"sonar_{k}" for k in range(n_beams)))


def beam_angles(n_beams: int) -> tuple[float, ...]:
    """Beam k at -pi + 2 pi k / K in the body frame: dead astern first, counter-clockwise (the
    values of ``ObservationConfig.beam_angles``, computed the same way)."""
    return tuple(float(a) for a in np.linspace(-math.pi, math.pi, n_beams, endpoint=False))


def sensor_definitions(obs_mode: str, angles: tuple[float, ...]) -> list[dict[str, Any]]:
    """One entry per sensor, in input order: name, unit, quantity, sampled, definition (and for a
    beam range its beam index and body angle)."""
    out = []
    for name in sensor_names(obs_mode, len(angles)):
        if name.startswith("range_"):
            k = int(name[6:])
            out.append(
                {
                    "name": name,
                    "unit": "m",
                    "quantity": "beam_range",
                    "sampled": "pose",
                    "beam": k,
                    "angle": angles[k],
                    "definition": _RANGE.format(k=k, angle=angles[k]),
                }
            )
            continue
        unit, quantity, sampled, definition = _SENSORS[name]
        out.append(
            {
                "name": name,
                "unit": unit,
                "quantity": quantity,
                "sampled": sampled,
                "definition": definition,
            }
        )
    return out


# --- the features -------------------------------------------------------------------------------

# op: "identity" (the sensor's value), "wrap_angle" (to [-pi, pi)), "sin", "cos",
# "over_sonar_range" (the sensor / sonar_range), "previous_command" (input tau_u or tau_r)
_WRAP = "wrap(psi) = (psi + pi) mod 2 pi - pi, with the floored mod: in [-pi, pi)"
_FEATURES: dict[str, tuple[str, str, str, str]] = {  # name: (unit, op, input, formula)
    "sigma": ("1", "identity", "sigma", "sigma"),
    "u": ("m/s", "identity", "u", "u"),
    "v": ("m/s", "identity", "v", "v"),
    "r": ("rad/s", "identity", "r", "r"),
    "x": ("m", "identity", "x", "x"),
    "y": ("m", "identity", "y", "y"),
    "psi": ("rad", "wrap_angle", "psi", _WRAP),
    "goal_distance": ("m", "identity", "goal_distance", "goal_distance"),
    "goal_bearing_sin": ("1", "sin", "goal_bearing", "sin(goal_bearing)"),
    "goal_bearing_cos": ("1", "cos", "goal_bearing", "cos(goal_bearing)"),
    "tau_u_prev": (
        "N",
        "previous_command",
        "tau_u",
        "tau_u commanded at the previous control instant (tau_initial[0] before the first "
        "command), not the one acting under an actuation delay",
    ),
    "tau_r_prev": (
        "N.m",
        "previous_command",
        "tau_r",
        "tau_r commanded at the previous control instant (tau_initial[1] before the first "
        "command), not the one acting under an actuation delay",
    ),
}


def feature_definitions(obs_mode: str, n_beams: int) -> list[dict[str, Any]]:
    """One entry per feature, in frame order: name, unit, op, input, formula."""
    out = []
    for name in feature_names(obs_mode, n_beams):
        if name.startswith("sonar_"):
            k = name[6:]
            unit, op, source, formula = (
                "1",
                "over_sonar_range",
                f"range_{k}",
                f"range_{k} / sonar_range",
            )
        else:
            unit, op, source, formula = _FEATURES[name]
        out.append({"name": name, "unit": unit, "op": op, "input": source, "formula": formula})
    return out


def derived(obs_mode: str, n_beams: int, angles: tuple[float, ...]) -> dict[str, Any]:
    """The fields the contract fixes given the observation mode and the beams: written into
    every export, checked on every read."""
    return {
        **RULES,
        "units": UNITS,
        "sensor_definitions": sensor_definitions(obs_mode, angles),
        "feature_definitions": feature_definitions(obs_mode, n_beams),
    }


# --- the network's own record -------------------------------------------------------------------

# ``cdrloa export`` writes these fields a second time into the ONNX *graph's* metadata_props (key
# TRAINED_KEY, one JSON object): what the network was trained with. Readers hold the model's
# metadata to it, so an edited field of the model metadata (a sonar_range the network never saw,
# an obs_mode it was not trained in) is refused by name instead of silently driving the loop.
TRAINED_KEY = "cdrloa.trained"
TRAINED_FIELDS = (
    "obs_mode",
    "features",
    "sensors",
    "frames",
    "sonar_range",
    "n_beams",
    "beam_angles",
    "actions",
    "delta_thrust",
    "rudder_moment",
    "thrust_range",
    "tau_initial",
    "control_interval",
    "episode_steps",
    "goal_tolerance",
    "actuation_delay",
    "sensor_latency",
    "disturbance_gain",
    "ends_at_goal",
)


def trained_record(document: dict[str, Any]) -> dict[str, Any]:
    """The graph record of a metadata document: TRAINED_FIELDS, by their short names."""
    return {name: document[PREFIX + name] for name in TRAINED_FIELDS}


def trained_problem(document: dict[str, Any], record_text: str | None) -> str | None:
    """Where the model metadata ``document`` departs from the graph's record of what the network
    was trained with (``record_text``: the JSON under TRAINED_KEY, None when absent), as one line
    naming the field; None when they agree."""
    if record_text is None:
        return (
            f"the network carries no {TRAINED_KEY} record (graph metadata_props) to hold the "
            "metadata to: not exported by this cdrloa"
        )
    try:
        record = decode(TRAINED_KEY, record_text)
    except ValueError as exc:
        return str(exc)
    if not isinstance(record, dict):
        return f"the network's {TRAINED_KEY} record is not an object"
    for name in TRAINED_FIELDS:
        have, want = document.get(PREFIX + name), record.get(name)
        if name not in record or not _same(have, want):
            return (
                f"metadata {PREFIX}{name} = {_short(json.dumps(have))} but the network was "
                f"trained with {_short(json.dumps(want))} (its {TRAINED_KEY} record): the "
                "metadata does not describe this network"
            )
    return None


# --- checks -------------------------------------------------------------------------------------


@cache
def schema() -> dict[str, Any]:
    """The JSON Schema of a metadata document (``cdrloa.<field>`` -> decoded JSON value)."""
    text = resources.files(__package__).joinpath(SCHEMA_RESOURCE).read_text(encoding="utf-8")
    return json.loads(text)


@cache
def _validator():
    import jsonschema

    cls = jsonschema.validators.validator_for(schema())
    cls.check_schema(schema())
    return cls(schema())


def decode(key: str, text: object) -> Any:
    """One metadata value: strict JSON (no NaN, no infinity, no number beyond the float range).
    Raises ValueError naming the key."""
    if not isinstance(text, str):
        raise ValueError(f"metadata {key}: {_short(text)} is not JSON text")

    def refuse(token: str):
        raise ValueError(f"metadata {key}: {token} is not a finite number")

    def number(token: str) -> float:
        value = float(token)
        if not math.isfinite(value):
            refuse(token)
        return value

    try:
        return json.loads(text, parse_constant=refuse, parse_float=number)
    except json.JSONDecodeError as exc:
        raise ValueError(f"metadata {key} is not JSON ({exc})") from None


def schema_problem(document: dict[str, Any]) -> str | None:
    """The first way ``document`` fails the schema, as one line naming the field; None: valid."""
    from jsonschema.exceptions import best_match

    error = best_match(_validator().iter_errors(document))
    if error is None:
        return None
    if error.validator == "required":
        missing = [k for k in error.validator_value if k not in error.instance]
        where = "".join(f"[{p!r}]" if isinstance(p, str) else f"[{p}]" for p in error.path)
        owner = f"metadata{where}" if where else "metadata"
        return f"{owner}: key {missing[0]!r} is missing"
    if error.validator == "additionalProperties" and not error.path:
        extra = sorted(set(error.instance) - set(schema()["properties"]))
        return f"metadata key {extra[0]!r} is not part of {FORMAT}"
    where = field_path(error.path)
    if "allOf" in error.schema_path and isinstance(error.instance, list | int | float):
        where += f" (with {PREFIX}obs_mode = {json.dumps(document.get(PREFIX + 'obs_mode'))})"
    if error.validator == "const":
        return (
            f"metadata {where} = {_short(json.dumps(error.instance))}; {FORMAT} requires "
            f"{_short(json.dumps(error.validator_value))}"
        )
    if error.validator == "enum":
        return (
            f"metadata {where} = {_short(json.dumps(error.instance))} is not one of "
            f"{json.dumps(error.validator_value)}"
        )
    return f"metadata {where}: {_short(error.message)}"


def field_path(path) -> str:
    """``cdrloa.actions[0][1]``, ``cdrloa.sensor_definitions[3].unit``."""
    parts = list(path)
    if not parts:
        return "(document)"
    text = str(parts[0])
    for p in parts[1:]:
        text += f"[{p}]" if isinstance(p, int) else f".{p}"
    return text


def consistency_problem(document: dict[str, Any]) -> str | None:
    """What the schema cannot say: the fields agree with one another and with the contract's
    definitions for this observation mode and beam count. ``document`` passed the schema."""
    get = lambda name: document[PREFIX + name]  # noqa: E731
    mode, n_beams = get("obs_mode"), get("n_beams")
    angles = beam_angles(n_beams) if mode == "relative" else ()
    expected = {
        "features": list(feature_names(mode, n_beams)),
        "sensors": list(sensor_names(mode, n_beams)),
        "beam_angles": list(angles),
        "actions": [list(a) for a in ACTIONS],
        "tau_initial": list(TAU_INITIAL),
        **derived(mode, n_beams, angles),
    }
    for name, want in expected.items():
        have = get(name)
        if not _same(have, want):
            return (
                f"metadata {PREFIX}{name} = {_short(json.dumps(have))} is not what {FORMAT} "
                f"defines for a {mode}-mode policy with {n_beams} beams: "
                f"{_short(json.dumps(want))}"
            )
    for name in ("actuation_delay", "sensor_latency", "disturbance_gain"):
        low, high = get(name)
        if not low <= high:
            return f"metadata {PREFIX}{name} = {json.dumps([low, high])} must have low <= high"
    low, high = get("thrust_range")
    if not low < high:
        return f"metadata {PREFIX}thrust_range = {json.dumps([low, high])} must have low < high"
    return None


def _same(a: Any, b: Any) -> bool:
    """JSON equality with numbers by value (1 == 1.0) and bools apart from numbers."""
    if isinstance(a, bool) or isinstance(b, bool):
        return type(a) is type(b) and a == b
    if isinstance(a, int | float) and isinstance(b, int | float):
        return a == b
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return type(a) is type(b) and a == b


def _short(text: object, limit: int = 160) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."
