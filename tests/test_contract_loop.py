"""The spec-only loop: a closed loop written from the policy contract (``docs/contract.md``,
``cdrloa.policy/2``) alone - fmpy's ``FMU2Slave`` for the vessel, onnxruntime for the network,
numpy and the standard library for the rest, every constant read from ``policy.onnx``'s metadata
- flies the same episodes as ``cdrloa validate``: the same action at every step and the same
outcome (success, collision, timeout), on random and certified scenarios, in both observation
modes, at the disturbance gain each policy was trained under, and with an actuation delay and a
sensor latency (contract section 7: fractions of the interval and more than one).

The ``SpecLoop`` section below imports nothing from cdrloa (checked by a test that reads this
file); only the harness at the bottom uses cdrloa, to export the fixture runs, to build the
vessel FMU (``vessel_fmu``) and to run the reference validation. Scenarios go to the loop as
plain numbers (start pose, goal point, goal tolerance, obstacle discs)."""

from __future__ import annotations

# ================================ the spec-only loop: no cdrloa below =========================
import json
import math
import shutil
from dataclasses import dataclass

import numpy as np
import onnxruntime as ort
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

CONTRACT = "cdrloa.policy/2"
# the rules the loop below implements; a policy stating other rules is not driven
RULES = {
    "stack_order": "newest_first",
    "padding": "zeros",
    "normalisation": "in_graph: (obs - obs_offset) / obs_scale",
    "greedy": "argmax_first",
    "thrust_rule": "integrate_saturate",
    "rudder_rule": "set",
    "previous_command": "commanded",
    "judged_at": "control_instants",
}
STATE = ("x", "y", "psi", "u", "v", "r")  # the vessel FMU's outputs
COMMANDS = ("tau_u", "tau_r")  # its inputs


@dataclass(frozen=True)
class Layout:
    """A scenario as numbers: start pose, goal point, goal disc radius, obstacles (x, y, r)."""

    start: tuple[float, float, float]
    goal: tuple[float, float]
    goal_tolerance: float
    obstacles: tuple[tuple[float, float, float], ...]


@dataclass(frozen=True)
class Episode:
    actions: list[int]
    states: np.ndarray  # (steps + 1, 6): x, y, psi, u, v, r at t_0 .. t_T
    success: bool
    collision: bool
    timeout: bool


def read_contract(onnx_path) -> tuple[ort.InferenceSession, dict]:
    """The session and the metadata (``cdrloa.<field>`` -> decoded JSON, prefix dropped)."""
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    props = session.get_modelmeta().custom_metadata_map
    meta = {k[len("cdrloa.") :]: json.loads(v) for k, v in props.items() if k.startswith("cdrloa.")}
    if meta["format"] != CONTRACT:
        raise ValueError(f"cdrloa.format = {meta['format']!r}; this loop implements {CONTRACT}")
    for rule, value in RULES.items():
        if meta[rule] != value:
            raise ValueError(f"cdrloa.{rule} = {meta[rule]!r}; this loop implements {value!r}")
    if meta["tau_initial"] != [0.0, 0.0] or meta["collision_factor"] != 2.0:
        raise ValueError("tau_initial and collision_factor differ from what this loop implements")
    return session, meta


class SpecLoop:
    """policy.onnx + the vessel FMU (FMI 2 co-simulation) in a closed loop, from the contract."""

    def __init__(self, onnx_path, fmu_path):
        self.session, self.meta = read_contract(onnx_path)
        m = self.meta
        self.input_name = self.session.get_inputs()[0].name
        self.h = float(m["control_interval"])
        self.steps = int(m["episode_steps"])
        self.frames, self.features = int(m["frames"]), list(m["features"])
        self.sensor_names = list(m["sensors"])
        self.actions = [tuple(a) for a in m["actions"]]
        self.beam_angles = np.array(m["beam_angles"], dtype=float)
        self.sonar_range = float(m["sonar_range"])
        description = read_model_description(str(fmu_path))
        self.vr = {v.name: v.valueReference for v in description.modelVariables}
        self.unzipped = extract(str(fmu_path))
        self.fmu = FMU2Slave(
            guid=description.guid,
            unzipDirectory=self.unzipped,
            modelIdentifier=description.coSimulation.modelIdentifier,
            instanceName="spec",
        )
        self.fmu.instantiate()
        self.fresh = True

    def close(self) -> None:
        self.fmu.terminate()
        self.fmu.freeInstance()
        shutil.rmtree(self.unzipped, ignore_errors=True)

    # --- the plant ---

    def _start(self, layout: Layout, gain: float) -> np.ndarray:
        if not self.fresh:
            self.fmu.reset()
        self.fresh = False
        x, y, psi = layout.start
        names = ("disturbance_gain", *STATE)
        self.fmu.setReal([self.vr[n] for n in names], [gain, x, y, psi, 0.0, 0.0, 0.0])
        self.fmu.setupExperiment(startTime=0.0)
        self.fmu.enterInitializationMode()
        self.fmu.exitInitializationMode()
        return self._state()

    def _state(self) -> np.ndarray:
        return np.array(self.fmu.getReal([self.vr[n] for n in STATE]), dtype=float)

    def _advance(self, t: float, dt: float, command: tuple[float, float]) -> np.ndarray:
        self.fmu.setReal([self.vr[n] for n in COMMANDS], list(command))
        self.fmu.doStep(currentCommunicationPoint=t, communicationStepSize=dt)
        return self._state()

    # --- the sensors (the pose given: sampled ``latency`` s before the instant) ---

    def _sensors(self, layout: Layout, state: np.ndarray) -> dict[str, float]:
        x, y, psi, u, v, r = (float(s) for s in state)
        gx, gy = layout.goal
        values = {
            "u": u,
            "v": v,
            "r": r,
            "x": x,
            "y": y,
            "psi": psi,
            "goal_distance": math.hypot(gx - x, gy - y),
            "goal_bearing": math.atan2(gy - y, gx - x) - psi,
            "sigma": float(
                any(
                    math.hypot(ox - x, oy - y) - rad < self.sonar_range
                    for ox, oy, rad in layout.obstacles
                )
            ),
        }
        for k, angle in enumerate(self.beam_angles):
            values[f"range_{k}"] = self._beam(layout, x, y, psi + angle)
        return {n: values[n] for n in self.sensor_names}

    def _beam(self, layout: Layout, x: float, y: float, direction: float) -> float:
        """Distance along the ray to the first obstacle surface, capped; 0 inside a disc."""
        dx, dy = math.cos(direction), math.sin(direction)
        nearest = self.sonar_range
        for ox, oy, rad in layout.obstacles:
            rx, ry = ox - x, oy - y
            along = dx * rx + dy * ry
            half_chord_sq = rad * rad - (rx * rx + ry * ry - along * along)
            if half_chord_sq < 0.0:
                continue  # the ray's line misses the disc
            root = math.sqrt(half_chord_sq)
            if along + root < 0.0:
                continue  # the disc lies behind
            nearest = min(nearest, max(along - root, 0.0))
        return nearest

    # --- the features ---

    def _frame(self, sensors: dict[str, float], tau_u: float, tau_r: float) -> np.ndarray:
        previous = {"tau_u": tau_u, "tau_r": tau_r}
        frame = []
        for d in self.meta["feature_definitions"]:
            op, source = d["op"], d["input"]
            if op == "identity":
                value = sensors[source]
            elif op == "wrap_angle":
                value = float(np.mod(sensors[source] + math.pi, 2.0 * math.pi) - math.pi)
            elif op == "sin":
                value = float(np.sin(sensors[source]))
            elif op == "cos":
                value = float(np.cos(sensors[source]))
            elif op == "over_sonar_range":
                value = sensors[source] / self.sonar_range
            elif op == "previous_command":
                value = previous[source]
            else:
                raise ValueError(f"feature op {op!r} is not in {CONTRACT}")
            frame.append(value)
        return np.array(frame, dtype=np.float32)

    # --- the episode ---

    def run(self, layout: Layout, gain: float, delay: float = 0.0, latency: float = 0.0) -> Episode:
        """One episode. With ``delay`` d the command issued at t_k acts from t_k + d; with
        ``latency`` l the pose sensed at t_k is the pose of t_k - l (the start pose before 0),
        the velocities current. The plant steps from event to event: the instants, the times
        commands take effect and the times poses are sampled."""
        m = self.meta
        h, eps = self.h, 1e-9 * self.h
        delta, moment = float(m["delta_thrust"]), float(m["rudder_moment"])
        low, high = (float(t) for t in m["thrust_range"])
        tau_u, tau_r = (float(t) for t in m["tau_initial"])
        stack = np.zeros((self.frames, len(self.features)), np.float32)  # padding: zeros
        state = self._start(layout, gain)
        states, actions, collided, reached = [state], [], [], []
        pending: list[tuple[float, tuple[float, float]]] = []  # (time it acts, command)
        in_force = (tau_u, tau_r)  # tau_initial until the first command acts
        between: dict[int, np.ndarray] = {}  # instant j -> the pose of t_j - l, sampled mid-step

        def push(j: int) -> None:
            """The frame of instant j, from the pose of t_j - l and the velocities of t_j."""
            true = states[j]
            when = j * h - latency
            if when < eps:
                pose = states[0][:3]
            elif abs(when / h - round(when / h)) * h < eps:
                pose = states[round(when / h)][:3]
            else:
                pose = between[j]
            sensed = np.concatenate([pose, true[3:]])
            stack[1:] = stack[:-1].copy()  # newest first
            stack[0] = self._frame(self._sensors(layout, sensed), tau_u, tau_r)

        push(0)
        t = 0.0
        for k in range(self.steps):
            q = self.session.run(None, {self.input_name: stack[None]})[0][0]
            if not np.isfinite(q).all():
                raise ValueError("non-finite Q-values: no greedy action")
            a = int(np.argmax(q))  # the first of the largest
            s_u, s_r = self.actions[a]
            tau_u = min(max(tau_u + s_u * delta, low), high)  # integrate, saturate
            tau_r = s_r * moment  # set
            pending.append((k * h + delay, (tau_u, tau_r)))
            end = (k + 1) * h
            # events in [t_k, t_k+1): commands taking effect, poses later instants sense
            events = [(when, 0, c) for when, c in pending if when < end - eps]
            pending = [(when, c) for when, c in pending if when >= end - eps]
            for j in range(k + 1, self.steps + 1):
                when = j * h - latency
                if k * h + eps < when < end - eps:
                    events.append((when, 1, j))
            for when, kind, what in sorted(events, key=lambda e: (e[0], e[1])):
                if when > t + eps:
                    state = self._advance(t, when - t, in_force)
                    t = when
                if kind == 0:
                    in_force = what
                else:
                    between[what] = state[:3].copy()
            state = self._advance(t, end - t, in_force)
            t = end
            actions.append(a)
            states.append(state)
            # judged on the true state at the control instant t_k
            x, y = float(state[0]), float(state[1])
            factor = float(m["collision_factor"])
            collided.append(
                any(math.hypot(ox - x, oy - y) < factor * rad for ox, oy, rad in layout.obstacles)
            )
            gx, gy = layout.goal
            reached.append(math.hypot(gx - x, gy - y) < layout.goal_tolerance)
            push(k + 1)
        if m["ends_at_goal"] and any(reached):
            last = reached.index(True) + 1
            collided, reached = collided[:last], reached[:last]
        success = any(reached) and not any(collided)
        collision = any(collided)
        return Episode(actions, np.array(states), success, collision, not success and not collision)


# ================================ the harness (cdrloa allowed) ================================
import ast  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

from cdrloa.export import export  # noqa: E402
from cdrloa.validate.command import validate  # noqa: E402

RUNS_DIR = Path(__file__).resolve().parent / "data" / "runs"
RUNS = {"paper": RUNS_DIR / "paper", "relative": RUNS_DIR / "relative"}
SETS = ("random:30:11", "certified:30:5")


def test_the_spec_loop_imports_nothing_from_cdrloa():
    source = Path(__file__).read_text()
    loop = source.split("# ================================ the harness")[0]
    for node in ast.walk(ast.parse(loop)):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = [node.module or ""]
        else:
            continue
        assert not any(n == "cdrloa" or n.startswith("cdrloa.") for n in names), names
    assert "cdrloa." not in "".join(
        line for line in loop.splitlines() if line.lstrip().startswith(("import", "from"))
    )


@pytest.mark.parametrize("scenarios", SETS)
@pytest.mark.parametrize("mode", ["paper", "relative"])
def test_the_spec_loop_flies_the_episodes_of_cdrloa_validate(
    onnx_files, vessel_fmu, mode, scenarios
):
    policy = onnx_files[mode]
    _, meta = read_contract(policy)
    gain = meta["disturbance_gain"][0]  # the conditions the policy was trained under
    outcome = validate(
        policy=policy, fmu=vessel_fmu, scenarios=scenarios, disturbance=gain, figures=False
    )
    (result,) = outcome.results
    loop = SpecLoop(policy, vessel_fmu)
    try:
        for episode, trace in _same_episodes(loop, result, gain):
            np.testing.assert_array_equal(episode.states, trace.states)
    finally:
        loop.close()
    assert len(result.episodes) == 30


def _same_episodes(loop: SpecLoop, result, gain: float, delay: float = 0.0, latency: float = 0.0):
    """Flies each of the validation's scenarios in the spec loop, asserts the same actions and
    outcome, and yields (spec episode, validate's trace) for the states to be compared."""
    for scenario, trace, metrics in zip(
        result.scenarios, result.traces, result.episodes, strict=True
    ):
        episode = loop.run(_layout(scenario), gain, delay, latency)
        assert episode.actions == trace.actions.tolist(), scenario.name
        outcome = (metrics.success, metrics.collision, metrics.timeout)
        assert (episode.success, episode.collision, episode.timeout) == outcome, scenario.name
        yield episode, trace


def _layout(scenario) -> Layout:
    return Layout(
        start=tuple(scenario.start),
        goal=tuple(scenario.goal),
        goal_tolerance=scenario.goal_tolerance,
        obstacles=tuple((o.x, o.y, o.radius) for o in scenario.obstacles),
    )


AVOID = Path(__file__).resolve().parent.parent / "policies" / "avoid"


@pytest.fixture(scope="module")
def avoid_onnx(tmp_path_factory) -> Path:
    """The shipped policy, trained under drawn delays and latencies."""
    return export(
        AVOID, tmp_path_factory.mktemp("spec-avoid"), c_code=False, fmu_versions=()
    ).onnx_path


@pytest.mark.parametrize("delay, latency", [(0.5, 0.0), (0.3, 0.1), (0.7, 0.25), (0.0, 0.5)])
def test_the_spec_loop_flies_delayed_episodes_as_cdrloa_validate(
    avoid_onnx, vessel_fmu, delay, latency
):
    """Delays and latencies off the interval, of a whole interval and beyond it: the plant is
    stepped at other event times (summed differently), so states agree to rounding and every
    action is the same."""
    outcome = validate(
        policy=avoid_onnx,
        fmu=vessel_fmu,
        scenarios="cluttered:12:5",
        disturbance=1.0,
        actuation_delay=delay,
        sensor_latency=latency,
        figures=False,
    )
    (result,) = outcome.results
    loop = SpecLoop(avoid_onnx, vessel_fmu)
    try:
        for episode, trace in _same_episodes(loop, result, 1.0, delay, latency):
            np.testing.assert_allclose(episode.states, trace.states, rtol=0, atol=1e-9)
        undelayed = loop.run(_layout(result.scenarios[0]), 1.0)
        assert undelayed.states.shape != trace.states.shape or not np.allclose(
            undelayed.states, result.traces[0].states
        )  # the timing changed the episode
    finally:
        loop.close()
    assert len(result.episodes) == 12
