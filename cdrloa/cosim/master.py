"""A fixed-step co-simulation master over the three FMUs of the closed loop: ``Vessel.fmu``
(the plant), ``Sensors.fmu`` (sonar, goal geometry and the episode outcome) and
``Controller.fmu`` (the exported policy), through ``cdrloa.fmi.fmu.FMU`` only: no onnxruntime,
no torch, no Python sensor model.

Connections are built from the variable names (see ``ClosedLoopSystem.connections``):

- ``Vessel.x, y, psi`` -> ``Sensors.x, y, psi``;
- every ``Controller`` input (the policy's sensors, in metadata order) from the ``Vessel``
  output of that name (the kinematic sensors u, v, r, x, y, psi), else the ``Sensors`` output
  of that name (sigma; goal_distance, goal_bearing, range_k);
- ``Controller.tau_u, tau_r`` -> ``Vessel.tau_u, tau_r``.

The scenario becomes ``Sensors`` parameters (``goal_x``, ``goal_y``, ``goal_tolerance``,
``n_obstacles``, ``obstacle_<k>_x/_y/_r``; unused obstacle slots get their start values) and
the vessel's start values (``x``, ``y``, ``psi``, optionally ``u``, ``v``, ``r``); the
disturbance gain is the ``Vessel`` parameter ``disturbance_gain``. The FMUs are instantiated
once and reset for every episode.

Coupling orders. Write t_k = k h (h defaults to the policy's control interval, 0.5 s),
y_V(t_k) for the vessel state after its step to t_k, g(.) for the (memoryless,
direct-feedthrough) Sensors map. The Controller samples its inputs inside ``doStep(t_k)`` and
its outputs then hold the commands for one control interval; before its first ``doStep`` they
are tau_u = tau_r = 0, action = -1. (With h shorter than the control interval it samples at
every control instant and holds in between; ``actions`` and ``taus`` are then per
communication step.)

``gauss-seidel`` (default; what the training environment does). At each t_k, k = 0..T-1:
read y_V(t_k) -> set Sensors inputs -> read Sensors outputs g(y_V(t_k)) -> set Controller
inputs -> ``Controller.doStep(t_k, h)`` -> read its commands -> set Vessel inputs ->
``Vessel.doStep(t_k, h)``, ``Sensors.doStep(t_k, h)``. At t = 0 that is the same sequence on
the start state. The command decided on y_V(t_k) drives the vessel over [t_k, t_k+1): the same
actions and (bitwise) the same states as ``VesselAvoidEnv`` + the onnxruntime policy.
``actions[k]`` is the decision at t_k and ``taus[k]`` its command, applied over [t_k, t_k+1).

``jacobi`` (what libcosim's fixed-step algorithm and ``fmpy.ssp`` do). Every FMU steps from
t_k on inputs set from the outputs read at t_k, before any FMU stepped from t_k:

- t = 0, initial outputs: after the reset the initial outputs are propagated along the
  connections until they are consistent, as libcosim's initialisation iterations and its
  transfer after initialisation do: Sensors inputs <- y_V(0) (the start state), Controller
  inputs <- (y_V(0), g(y_V(0))), Vessel inputs <- the Controller's initial outputs (0, 0).
  (``fmpy.ssp.simulate_ssp`` does not: it starts every connection at 0.0.)
- step k: ``Vessel``, ``Sensors``, ``Controller`` each ``doStep(t_k, h)`` on those inputs (in
  any order: none sees another's step); then every output is read at t_k+1 -- y_V(t_k+1);
  the Sensors outputs, still g(y_V(t_k)) (computed from the inputs set at t_k); the commands
  decided at t_k -- and only then every input is set from them.

So the Controller at t_k sees the kinematics y_V(t_k) but g(y_V(t_k-1)) from the Sensors
(g(y_V(0)) at k = 0), and the Vessel applies over [t_k, t_k+1) the command decided at t_k-1
(0 over the first interval): one sample of delay per hop through an FMU whose output at
t_k+1 depends on its inputs at t_k (the Sensors and the Controller; the Vessel's outputs are
its state). ``actions[k]`` is still the decision at t_k; ``taus[k]`` is what the vessel applied
over [t_k, t_k+1), i.e. the command of ``actions[k-1]`` (``taus[0]`` the initial outputs); the
last decision is never applied. That delay changes the closed loop: at h = 0.5 s the committed
policies, collision-free under ``gauss-seidel``, collide under ``jacobi``.

In both orders ``collided[k]``, ``reached[k]``, ``min_clearance[k]`` and
``distance_to_goal[k]`` are the Sensors' outcome outputs for ``states[k]`` (the master reads
them after setting the Sensors inputs to y_V(t_k); in ``jacobi`` that read is a look outside
the exchange, which changes no FMU and no value the others see).
"""

from __future__ import annotations

import math
import re
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..fmi.fmu import FMU
from ..policy.metadata import PolicyMetadata
from ..world.scenario import Scenario
from .trace import EpisodeTrace

ORDERS = ("gauss-seidel", "jacobi")
VESSEL, SENSORS, CONTROLLER = "Vessel", "Sensors", "Controller"
STATE = ("x", "y", "psi", "u", "v", "r")  # the Vessel's outputs, its state
POSE = ("x", "y", "psi")  # the Sensors' inputs
COMMANDS = ("tau_u", "tau_r")  # the Vessel's inputs, the Controller's commands
OUTCOME = ("distance_to_goal", "min_clearance", "collided", "reached")  # Sensors outputs
SCENARIO_PARAMETERS = ("goal_x", "goal_y", "goal_tolerance", "n_obstacles")
DISTURBANCE = "disturbance_gain"
# what cdrloa.cosim.sensors_fmu bakes into a Sensors.fmu, in its generated sources/sensors_config.h
_SENSORS_CONFIG = "sources/sensors_config.h"
_DEFINES = {
    "obs_mode": re.compile(r'^#define SENSORS_MODE_NAME "(\w+)"', re.M),
    "sonar_range": re.compile(r"^#define SENSORS_SONAR_RANGE (\S+)", re.M),
    "n_beams": re.compile(r"^#define SENSORS_N_BEAMS (\d+)", re.M),
}


class CosimError(ValueError):
    """The FMUs, the metadata or a scenario do not fit together; the message says how."""


@dataclass(frozen=True)
class Connection:
    """``start_element.start_connector`` -> ``end_element.end_connector`` (SSP terms)."""

    start_element: str
    start_connector: str
    end_element: str
    end_connector: str

    def __str__(self) -> str:
        return (
            f"{self.start_element}.{self.start_connector} -> "
            f"{self.end_element}.{self.end_connector}"
        )


def _names(fmu: FMU, causality: str) -> list[str]:
    return [v.name for v in fmu.model_description.modelVariables if v.causality == causality]


def _require(fmu: FMU, role: str, causality: str, names: Sequence[str]) -> None:
    have = set(_names(fmu, causality))
    missing = [n for n in names if n not in have]
    if missing:
        raise CosimError(
            f"{role} FMU {fmu.path} lacks the {causality} variable(s) {missing} "
            f"(its {causality}s: {sorted(have) or 'none'})"
        )


def obstacle_slots(sensors: FMU) -> int:
    """How many obstacles the Sensors FMU takes: its ``obstacle_<k>_x/_y/_r`` parameter
    triples, k = 0..K-1 without gaps."""
    params = set(_names(sensors, "parameter"))
    k = 0
    while {f"obstacle_{k}_x", f"obstacle_{k}_y", f"obstacle_{k}_r"} <= params:
        k += 1
    return k


class ClosedLoopSystem:
    """The Vessel, Sensors and Controller FMUs of one policy, instantiated once and connected by
    name; ``run_episode`` resets them and steps them in either coupling order.

    ``metadata`` is the exported policy's (``ExportResult.metadata``): the Controller's inputs
    must be its ``sensors``, in order, and each must be a Vessel or a Sensors output.
    ``vessel_parameters`` are further Vessel parameter overrides (e.g. hydrodynamic
    coefficients), applied at every reset; ``disturbance_gain`` is set per episode.
    """

    def __init__(
        self,
        vessel_fmu: str | Path,
        sensors_fmu: str | Path,
        controller_fmu: str | Path,
        metadata: PolicyMetadata,
        *,
        vessel_parameters: Mapping[str, float] | None = None,
    ):
        self.metadata = metadata
        self.paths = {
            VESSEL: Path(vessel_fmu),
            SENSORS: Path(sensors_fmu),
            CONTROLLER: Path(controller_fmu),
        }
        self.fmus: dict[str, FMU] = {}
        try:
            for role, path in self.paths.items():
                self.fmus[role] = FMU(
                    path, instance_name=role.lower(), logger_name=f"cdrloa.cosim.{role.lower()}"
                )
            self._check_variables()
            self.max_obstacles = obstacle_slots(self.sensors)
            self.connections = self._connect()
            self._check_sensors_config()
            self._vessel_defaults = dict(vessel_parameters or {})
            self.vessel.set_parameters(self._vessel_defaults)
            self._make_ports()
        except BaseException:
            self.close()
            raise

    # --- structure ------------------------------------------------------------------------

    @property
    def vessel(self) -> FMU:
        return self.fmus[VESSEL]

    @property
    def sensors(self) -> FMU:
        return self.fmus[SENSORS]

    @property
    def controller(self) -> FMU:
        return self.fmus[CONTROLLER]

    def _check_variables(self) -> None:
        v, s, c = self.vessel, self.sensors, self.controller
        _require(v, VESSEL, "output", STATE)
        _require(v, VESSEL, "input", COMMANDS)
        _require(v, VESSEL, "parameter", (DISTURBANCE,))
        _require(s, SENSORS, "input", POSE)
        _require(s, SENSORS, "parameter", SCENARIO_PARAMETERS)
        _require(s, SENSORS, "output", OUTCOME)
        _require(c, CONTROLLER, "output", (*COMMANDS, "action"))
        if obstacle_slots(s) == 0:
            raise CosimError(
                f"{SENSORS} FMU {s.path.name} has no obstacle_<k>_x/_y/_r parameters "
                "(obstacle_0_x, obstacle_0_y, obstacle_0_r, ...)"
            )
        inputs, sensors = _names(c, "input"), list(self.metadata.sensors)
        if inputs != sensors:
            raise CosimError(
                f"{CONTROLLER} FMU {c.path.name} has the inputs {inputs}, but the policy "
                f"metadata ({self.metadata.run_name}, {self.metadata.obs_mode} mode) lists the "
                f"sensors {sensors}: the FMU was not exported with this metadata"
            )

    def _check_sensors_config(self) -> None:
        """A Sensors.fmu built by ``cdrloa.cosim.sensors_fmu`` ships the observation settings it was
        built for (``sources/sensors_config.h``): they must be the policy's. (Other Sensors
        FMUs are taken as they are.)"""
        try:
            with zipfile.ZipFile(self.paths[SENSORS]) as z:
                header = z.read(_SENSORS_CONFIG).decode(errors="replace")
        except KeyError:
            return
        m = self.metadata
        wanted = {"obs_mode": m.obs_mode, "sonar_range": m.sonar_range}
        if m.obs_mode == "relative":
            wanted["n_beams"] = m.n_beams
        diffs = []
        for key, want in wanted.items():
            found = _DEFINES[key].search(header)
            if found is None:
                continue
            have = found.group(1)
            same = (float(have) == float(want)) if key != "obs_mode" else have == want
            if not same:
                diffs.append(f"{key} = {have} in the Sensors FMU, {want!r} in the policy")
        if diffs:
            raise CosimError(
                f"{SENSORS} FMU {self.paths[SENSORS].name} was built for other observation "
                f"settings than policy {m.run_name}: " + "; ".join(diffs)
            )

    def _connect(self) -> tuple[Connection, ...]:
        vessel_out = _names(self.vessel, "output")
        sensor_out = _names(self.sensors, "output")
        connections = [Connection(VESSEL, n, SENSORS, n) for n in POSE]
        unresolved = []
        for name in self.metadata.sensors:
            if name in vessel_out:
                connections.append(Connection(VESSEL, name, CONTROLLER, name))
            elif name in sensor_out:
                connections.append(Connection(SENSORS, name, CONTROLLER, name))
            else:
                unresolved.append(name)
        if unresolved:
            raise CosimError(
                f"{CONTROLLER} input(s) {unresolved} are neither {VESSEL} outputs {vessel_out} "
                f"nor {SENSORS} outputs {sensor_out}: the controller's inputs must be vessel "
                f"outputs and sensor outputs (is {self.paths[SENSORS].name} built for "
                f"{self.metadata.obs_mode} mode?)"
            )
        connections += [Connection(CONTROLLER, n, VESSEL, n) for n in COMMANDS]
        return tuple(connections)

    def _make_ports(self) -> None:
        v, s, c = self.vessel, self.sensors, self.controller
        from_sensors = [x.start_connector for x in self.connections if x.start_element == SENSORS]
        self._v_out, self._v_in = v.port(STATE), v.port(COMMANDS)
        self._s_in = s.port(POSE)
        self._s_out = s.port((*from_sensors, *OUTCOME))
        self._c_in = c.port(self.metadata.sensors)
        self._c_out = c.port((*COMMANDS, "action"))
        # Controller inputs gathered from [vessel state, sensor outputs]
        sources = [*STATE, *from_sensors]

        def source_index(x: Connection) -> int:
            if x.start_element == VESSEL:
                return STATE.index(x.start_connector)
            return len(STATE) + from_sensors.index(x.start_connector)

        to_controller = [x for x in self.connections if x.end_element == CONTROLLER]
        self._gather = np.array([source_index(x) for x in to_controller])
        self._sources = np.zeros(len(sources))
        self._n_from_sensors = len(from_sensors)

    # --- per-episode values ---------------------------------------------------------------

    def sensor_parameters(self, scenario: Scenario) -> dict[str, float]:
        """The Sensors parameters of ``scenario`` (every obstacle slot: unused ones at their
        start values), after checking it fits the FMU."""
        obstacles = scenario.obstacle_array()
        if len(obstacles) > self.max_obstacles:
            raise CosimError(
                f"scenario {scenario.name!r} has {len(obstacles)} obstacles; the Sensors FMU "
                f"{self.paths[SENSORS].name} takes at most {self.max_obstacles}"
            )
        variables = self.sensors.variables
        params = {
            "goal_x": scenario.goal[0],
            "goal_y": scenario.goal[1],
            "goal_tolerance": scenario.goal_tolerance,
            "n_obstacles": float(len(obstacles)),
        }
        for k in range(self.max_obstacles):
            for j, axis in enumerate(("x", "y", "r")):
                name = f"obstacle_{k}_{axis}"
                start = variables[name].start
                params[name] = float(obstacles[k, j]) if k < len(obstacles) else float(start)
        return params

    def start_values(self, scenario: Scenario, start_state=None) -> dict[str, float]:
        """The Vessel's start values: the scenario's start pose at rest, or ``start_state``: 3
        (pose) or 6 (state) numbers, or a mapping over x, y, psi, u, v, r that overrides some
        of the scenario's start."""
        pose = dict(zip(POSE, map(float, scenario.start), strict=True))
        if start_state is None:
            return pose
        if isinstance(start_state, Mapping):
            unknown = sorted(set(start_state) - set(STATE))
            if unknown:
                raise CosimError(f"start_state has unknown keys {unknown}; use {list(STATE)}")
            return {**pose, **{k: float(v) for k, v in start_state.items()}}
        values = [float(s) for s in start_state]
        if len(values) not in (3, 6):
            raise CosimError(f"start_state has {len(values)} values; give 3 {POSE} or 6 {STATE}")
        return dict(zip(STATE, values, strict=False))

    def vessel_parameters(self, disturbance_gain: float) -> dict[str, float]:
        return {**self._vessel_defaults, DISTURBANCE: float(disturbance_gain)}

    # --- simulation -----------------------------------------------------------------------

    def reset(self, scenario: Scenario, *, disturbance_gain: float, start_state=None) -> None:
        """Resets the three FMUs for an episode of ``scenario`` (t = 0)."""
        sensor_params = self.sensor_parameters(scenario)
        start = self.start_values(scenario, start_state)
        self.vessel.set_parameters(self.vessel_parameters(disturbance_gain))
        self.sensors.set_parameters(sensor_params)
        self.vessel.reset(start)
        self.sensors.reset()
        self.controller.reset()

    def run_episode(
        self,
        scenario: Scenario,
        *,
        disturbance_gain: float,
        steps: int = 50,
        h: float | None = None,
        order: str = "gauss-seidel",
        start_state=None,
    ) -> EpisodeTrace:
        """One episode of ``steps`` communication steps of ``h`` (default: the policy's control
        interval); see the module docstring for what each ``order`` does."""
        if order not in ORDERS:
            raise CosimError(f"order = {order!r} must be one of {list(ORDERS)}")
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise CosimError(f"steps = {steps!r} must be a positive integer")
        h = self.metadata.control_interval if h is None else float(h)
        if not (math.isfinite(h) and h > 0.0):
            raise CosimError(f"h = {h!r} must be positive and finite")
        self.reset(scenario, disturbance_gain=disturbance_gain, start_state=start_state)
        trace = _empty_trace(steps, order)
        (self._gauss_seidel if order == "gauss-seidel" else self._jacobi)(trace, steps, h)
        return trace

    def _sense(self, state: np.ndarray) -> np.ndarray:
        """Sensors inputs <- the pose of ``state``; returns the Sensors outputs (a view)."""
        self._s_in.values[:] = state[:3]
        self.sensors.set(self._s_in)
        return self.sensors.get(self._s_out)

    def _controller_inputs(self, state: np.ndarray, sensed: np.ndarray) -> None:
        src = self._sources
        src[: len(STATE)] = state
        src[len(STATE) :] = sensed[: self._n_from_sensors]
        self._c_in.values[:] = src[self._gather]
        self.controller.set(self._c_in)

    def _record_outcome(self, trace: EpisodeTrace, k: int, sensed: np.ndarray) -> None:
        d, clearance, collided, reached = sensed[self._n_from_sensors :]
        trace.distance_to_goal[k], trace.min_clearance[k] = d, clearance
        trace.collided[k], trace.reached[k] = collided > 0.5, reached > 0.5

    def _gauss_seidel(self, trace: EpisodeTrace, steps: int, h: float) -> None:
        v, s, c = self.vessel, self.sensors, self.controller
        state = v.get(self._v_out)
        for k in range(steps):
            trace.states[k] = state
            sensed = self._sense(state)
            self._record_outcome(trace, k, sensed)
            self._controller_inputs(state, sensed)
            c.do_step(h)
            commands = c.get(self._c_out)
            trace.taus[k] = commands[:2]
            trace.actions[k] = int(commands[2])
            self._v_in.values[:] = commands[:2]
            v.set(self._v_in)
            v.do_step(h)
            s.do_step(h)
            state = v.get(self._v_out)
        trace.states[steps] = state
        self._record_outcome(trace, steps, self._sense(state))

    def _jacobi(self, trace: EpisodeTrace, steps: int, h: float) -> None:
        v, s, c = self.vessel, self.sensors, self.controller
        # t = 0: the initial outputs, propagated along the connections until consistent
        state = v.get(self._v_out)
        trace.states[0] = state
        sensed = self._sense(state)
        self._record_outcome(trace, 0, sensed)
        self._controller_inputs(state, sensed)
        commands = c.get(self._c_out)  # before its first doStep: tau 0, action -1
        self._v_in.values[:] = commands[:2]
        v.set(self._v_in)
        for k in range(steps):
            trace.taus[k] = self._v_in.values  # what the vessel applies over [t_k, t_k+1)
            v.do_step(h)
            s.do_step(h)
            c.do_step(h)
            # exchange at t_k+1: read every output, then set every input
            state = v.get(self._v_out)
            sensed = s.get(self._s_out)  # g(y_V(t_k)): computed from the inputs set at t_k
            commands = c.get(self._c_out)  # decided at t_k
            trace.actions[k] = int(commands[2])
            trace.states[k + 1] = state
            self._controller_inputs(state, sensed)
            self._v_in.values[:] = commands[:2]
            v.set(self._v_in)
            # Sensors inputs <- y_V(t_k+1); reading its outputs now gives the outcome of
            # state k+1 (what the Controller sees only at t_k+2)
            self._record_outcome(trace, k + 1, self._sense(state))

    # --- life cycle -----------------------------------------------------------------------

    def close(self) -> None:
        for fmu in self.fmus.values():
            fmu.close()

    def __enter__(self) -> ClosedLoopSystem:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        names = ", ".join(f"{r}={p.name}" for r, p in self.paths.items())
        return f"<ClosedLoopSystem {names}, {self.metadata.obs_mode} mode>"


def _empty_trace(steps: int, order: str) -> EpisodeTrace:
    return EpisodeTrace(
        states=np.zeros((steps + 1, len(STATE))),
        actions=np.zeros(steps, np.int64),
        taus=np.zeros((steps, 2)),
        collided=np.zeros(steps + 1, bool),
        reached=np.zeros(steps + 1, bool),
        min_clearance=np.zeros(steps + 1),
        distance_to_goal=np.zeros(steps + 1),
        order=order,
    )
