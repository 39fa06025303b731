"""``Sensors.fmu``: the sonar and goal geometry of ``observation.measure`` as a co-simulation FMU
(FMI 2.0 or 3.0), so a closed loop can be built from FMUs alone: Vessel.fmu -> Sensors.fmu ->
Controller.fmu -> Vessel.fmu.

The C model is ``fmu_build/sensors/`` (``sensors_geometry.c``: the bitwise twin of
``geometry.py``; ``sensors_binding.c``: the variable table). What an ``ObservationConfig`` fixes
-- mode, beams, sonar range -- and the number of obstacle slots go into a generated header,
``sensors_config.h``, shipped in the FMU's ``sources/`` like every other file, so a rebuild from
there needs no ``-D`` flags.

Variables (value references in this order):

- inputs ``x``, ``y``, ``psi``: the vessel pose [m, m, rad];
- outputs, computed from the inputs set at the same communication point (direct feedthrough):
  paper mode ``sigma``; relative mode ``goal_distance``, ``goal_bearing``,
  ``range_0..range_{K-1}``; both modes ``distance_to_goal``, ``min_clearance`` (+inf without
  obstacles), ``collided`` and ``reached`` (0 or 1);
- parameters (fixed): ``goal_x``, ``goal_y``, ``goal_tolerance``, ``n_obstacles`` (an integer,
  0..max_obstacles) and ``obstacle_<k>_x``, ``obstacle_<k>_y``, ``obstacle_<k>_r`` for every
  slot k; only the first ``n_obstacles`` slots count. The defaults are the paper scenario.

The kinematic sensors (u, v, r, x, y, psi) are not outputs: a controller takes them from the
vessel. ``sensor_parameters`` turns a ``Scenario`` into the parameters, ``outputs_of`` a
``Measurement`` into the outputs the FMU gives for it.
"""

from __future__ import annotations

import hashlib
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from ..env.observation import Measurement, ObservationConfig
from ..fmi.builder import BuildError, BuildOptions, ModelSpec, build_fmu
from ..world.scenario import Obstacle, Scenario, paper_scenario

IDENTIFIER = "Sensors"
CONFIG_HEADER = "sensors_config.h"
SOURCES = ("sensors_binding.c", "sensors_geometry.c")
HEADERS = ("sensors_geometry.h", CONFIG_HEADER)
INPUTS = ("x", "y", "psi")
OUTCOME_OUTPUTS = ("distance_to_goal", "min_clearance", "collided", "reached")
DEFAULT_MAX_OBSTACLES = 16
MAX_OBSTACLES_LIMIT = 1024  # keeps the variable table (3 parameters per slot) reasonable


class SensorsFMUError(BuildError):
    """Sensors.fmu could not be built; the message names the argument or the failing step."""


def output_names(config: ObservationConfig) -> tuple[str, ...]:
    """The FMU's outputs for ``config``, in value-reference order."""
    if config.obs_mode == "paper":
        return ("sigma", *OUTCOME_OUTPUTS)
    beams = tuple(f"range_{k}" for k in range(config.n_beams))
    return ("goal_distance", "goal_bearing", *beams, *OUTCOME_OUTPUTS)


def outputs_of(config: ObservationConfig, m: Measurement) -> np.ndarray:
    """What the FMU outputs (``output_names`` order) for the pose ``m`` was measured at."""
    if config.obs_mode == "paper":
        sensors = (m.sigma,)
    else:  # goal_distance, goal_bearing, then the ranges; u, v, r are the vessel's
        sensors = (m.sensors[0], m.sensors[1], *m.sensors[5:])
    outcome = (m.distance_to_goal, m.min_clearance, float(m.collided), float(m.reached))
    return np.array((*sensors, *outcome), dtype=np.float64)


def sensor_parameters(
    scenario: Scenario, max_obstacles: int = DEFAULT_MAX_OBSTACLES
) -> dict[str, float]:
    """The FMU parameters that describe ``scenario`` (goal, tolerance, every obstacle slot;
    unused slots get the default radius so that they stay valid)."""
    n = len(scenario.obstacles)
    if n > max_obstacles:
        raise ValueError(
            f"scenario {scenario.name!r} has {n} obstacles; this Sensors.fmu has "
            f"max_obstacles = {max_obstacles} slots"
        )
    params = {
        "goal_x": scenario.goal[0],
        "goal_y": scenario.goal[1],
        "goal_tolerance": scenario.goal_tolerance,
        "n_obstacles": float(n),
    }
    for k in range(max_obstacles):
        ob = scenario.obstacles[k] if k < n else Obstacle(0.0, 0.0)
        params[f"obstacle_{k}_x"] = ob.x
        params[f"obstacle_{k}_y"] = ob.y
        params[f"obstacle_{k}_r"] = ob.radius
    return params


def _c_double(x: float) -> str:
    """A C literal that reads back as exactly ``x``: repr is the shortest round trip, and C
    compilers round decimal literals correctly."""
    if not math.isfinite(float(x)):
        raise SensorsFMUError(f"{x!r} has no C literal")
    return repr(float(x))


def _checked_max_obstacles(max_obstacles: int) -> int:
    ok = isinstance(max_obstacles, (int, np.integer)) and not isinstance(max_obstacles, bool)
    if not ok or not 1 <= max_obstacles <= MAX_OBSTACLES_LIMIT:
        raise SensorsFMUError(
            f"max_obstacles = {max_obstacles!r} must be an integer in [1, {MAX_OBSTACLES_LIMIT}]"
        )
    return int(max_obstacles)


def _token(text: str) -> str:
    """A GUID-shaped instantiation token that changes with the configuration."""
    h = hashlib.sha256(text.encode()).hexdigest()
    return f"{{{h[0:8]}-{h[8:12]}-{h[12:16]}-{h[16:20]}-{h[20:32]}}}"


def config_header(config: ObservationConfig, max_obstacles: int = DEFAULT_MAX_OBSTACLES) -> str:
    """``sensors_config.h`` for ``config`` with ``max_obstacles`` obstacle slots."""
    max_obstacles = _checked_max_obstacles(max_obstacles)
    defaults = paper_scenario()
    slots = []
    for k in range(max_obstacles):
        ob = defaults.obstacles[k] if k < len(defaults.obstacles) else Obstacle(0.0, 0.0)
        slots.append(f"    X({k}, {_c_double(ob.x)}, {_c_double(ob.y)}, {_c_double(ob.radius)})")
    angles = ", ".join(_c_double(a) for a in config.beam_angles)
    mode = config.obs_mode
    body = [
        "#ifndef CDRLOA_SENSORS_CONFIG_H",
        "#define CDRLOA_SENSORS_CONFIG_H",
        "",
        "#define SENSORS_MODE_PAPER 0",
        "#define SENSORS_MODE_RELATIVE 1",
        f"#define SENSORS_MODE SENSORS_MODE_{mode.upper()}",
        f'#define SENSORS_MODE_NAME "{mode}"',
        f"#define SENSORS_SONAR_RANGE {_c_double(config.sonar_range)}",
        f"#define SENSORS_N_BEAMS {config.n_beams}",
        "/* ObservationConfig.beam_angles [rad], body frame, exactly */",
        f"#define SENSORS_BEAM_ANGLES {{{angles}}}",
        "/* X(k) for each beam: the outputs range_k (relative mode) */",
        "#define SENSORS_BEAM_SLOTS(X) " + " ".join(f"X({k})" for k in range(config.n_beams)),
        f"#define SENSORS_MAX_OBSTACLES {max_obstacles}",
        "",
        "/* defaults: the paper scenario (cdrloa.world.scenario.paper_scenario) */",
        f"#define SENSORS_DEFAULT_GOAL_X {_c_double(defaults.goal[0])}",
        f"#define SENSORS_DEFAULT_GOAL_Y {_c_double(defaults.goal[1])}",
        f"#define SENSORS_DEFAULT_GOAL_TOLERANCE {_c_double(defaults.goal_tolerance)}",
        f"#define SENSORS_DEFAULT_N_OBSTACLES {min(len(defaults.obstacles), max_obstacles)}.0",
        "/* X(k, default x, default y, default radius) for each obstacle slot */",
        "#define SENSORS_OBSTACLE_SLOTS(X) \\",
        " \\\n".join(slots),
        "",
    ]
    text = "\n".join(body)
    head = (
        f"/* Generated by cdrloa.cosim.sensors_fmu for obs_mode = {mode!r}, n_beams = "
        f"{config.n_beams}, sonar_range = {config.sonar_range!r}, max_obstacles = "
        f"{max_obstacles}. Do not edit. */"
    )
    return "\n".join((head, text, f'#define SENSORS_TOKEN "{_token(text)}"', "", "#endif", ""))


def sensors_spec(directory: str | os.PathLike) -> ModelSpec:
    """The model for ``build_fmu``, with the generated header in ``directory``."""
    return ModelSpec(
        identifier=IDENTIFIER,
        sources=SOURCES,
        headers=HEADERS,
        folder="sensors",
        extra_dirs=(Path(directory),),
        output_name="Sensors.fmu",
    )


def build_sensors_fmu(
    output: str | os.PathLike,
    config: ObservationConfig,
    fmi_version: int = 2,
    max_obstacles: int = DEFAULT_MAX_OBSTACLES,
) -> Path:
    """Builds Sensors.fmu for ``config`` at ``output`` (replaced atomically); returns its path.

    Raises ``SensorsFMUError`` (a ``BuildError``) naming the bad argument or the failed step.
    """
    if not isinstance(config, ObservationConfig):
        raise SensorsFMUError(
            f"config must be an ObservationConfig, got {type(config).__name__}: {config!r}"
        )
    if fmi_version not in (2, 3) or isinstance(fmi_version, bool):
        raise SensorsFMUError(f"fmi_version = {fmi_version!r} must be 2 or 3")
    header = config_header(config, max_obstacles)
    output = Path(output)
    with tempfile.TemporaryDirectory(prefix="cdrloa-sensors-") as tmp:
        (Path(tmp) / CONFIG_HEADER).write_text(header)
        try:
            return build_fmu(output, BuildOptions(fmi_version=fmi_version), sensors_spec(tmp))
        except BuildError as exc:
            raise SensorsFMUError(f"building {output.name} (FMI {fmi_version}.0): {exc}") from None
