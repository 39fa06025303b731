"""The loop's timing (cdrloa.plant.timing) and the environment under it: actuation delay and
sensor latency, fixed or drawn per episode."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import cdrloa
from cdrloa.env.observation import ObservationConfig, ObservationPipeline, measure
from cdrloa.plant.model import VesselModel, eq11_disturbance
from cdrloa.plant.timing import MAX_DELAY, LoopTiming, check_delay
from cdrloa.plant.vessel import Plant
from cdrloa.world.layouts import certified_random_scenario

T = 0.5
# a fixed command sequence: thrust ramps, rudder alternates (distinct values, so a shift shows)
COMMANDS = [(5.0 * min(k + 1, 3), 5.0 if k % 3 else -5.0) for k in range(12)]


def _fly(plant, timing, start=(0.0, 0.0, 0.0), commands=COMMANDS):
    """States and sensed states at the instants 1..n under ``timing``."""
    x, y, psi = start
    timing.reset(plant.reset(initial_state={"x": x, "y": y, "psi": psi}))
    out = [timing.step(plant, tu, tr) for tu, tr in commands]
    return np.array([s for s, _ in out]), np.array([z for _, z in out])


def _by_hand(plant, pieces, start=(0.0, 0.0, 0.0)):
    """The plant stepped through ``pieces``: per interval a list of (duration, tau_u, tau_r);
    returns the state at the end of each interval and at every 'mark' (duration 0 entries)."""
    x, y, psi = start
    state = np.array(plant.reset(initial_state={"x": x, "y": y, "psi": psi}))
    ends, marks = [], []
    for interval in pieces:
        for h, tu, tr in interval:
            if h == 0.0:
                marks.append(state.copy())
            else:
                state = np.array(plant.step(tu, tr, h))
        ends.append(state)
    return np.array(ends), marks


def test_no_delay_is_one_step_per_interval(vessel_fmu):
    with Plant(vessel_fmu, step_size=T) as plant:
        states, sensed = _fly(plant, LoopTiming(T))
        expected, _ = _by_hand(plant, [[(T, *c)] for c in COMMANDS])
    assert np.array_equal(states, expected) and np.array_equal(sensed, states)


@pytest.mark.parametrize("delay", [0.2, 0.5, 0.8, 1.0, 1.35])
def test_a_delayed_command_acts_delay_seconds_after_its_instant(vessel_fmu, delay):
    """Hand-computed: over interval k the command issued at instant j acts from j T + d on, the
    previous one (or 0 N, 0 N·m before the first acts) until then."""
    whole = math.floor(delay / T + 1e-9)
    rest = delay - whole * T

    def acting(j):
        return COMMANDS[j] if j >= 0 else (0.0, 0.0)

    pieces = []
    for k in range(len(COMMANDS)):
        j = k - whole  # the command that takes effect in interval k (none yet when j < 0)
        if rest < 1e-12 or j < 0:
            pieces.append([(T, *acting(j))])
        else:
            pieces.append([(rest, *acting(j - 1)), (T - rest, *acting(j))])
    with Plant(vessel_fmu, step_size=T) as plant:
        states, sensed = _fly(plant, LoopTiming(T, actuation_delay=delay))
        expected, _ = _by_hand(plant, pieces)
    assert np.array_equal(states, expected)
    assert np.array_equal(sensed, states)  # no latency


def test_a_one_interval_delay_shifts_the_commands_by_one_step(vessel_fmu):
    with Plant(vessel_fmu, step_size=T) as plant:
        delayed, _ = _fly(plant, LoopTiming(T, actuation_delay=T))
        shifted, _ = _fly(plant, LoopTiming(T), commands=[(0.0, 0.0), *COMMANDS[:-1]])
    assert np.array_equal(delayed, shifted)


def test_the_delayed_trajectory_matches_the_vessel_model(vessel_fmu):
    """The same delay line integrated independently: the numpy model in the FMU's sub-steps,
    calm water, commands acting 0.3 s late (within 1e-9 of the FMU)."""
    delay = 0.3
    with Plant(vessel_fmu, step_size=T, parameters={"disturbance_gain": 0.0}) as plant:
        states, _ = _fly(plant, LoopTiming(T, actuation_delay=delay))
        model = VesselModel.from_plant(plant)
    state = (0.0,) * 6
    previous = (0.0, 0.0)
    for k, command in enumerate(COMMANDS):
        state = model.advance(state, *previous, delay, t=k * T)
        state = model.advance(state, *command, T - delay, t=k * T + delay)
        previous = command
        assert np.allclose(state, states[k], rtol=0, atol=1e-9), k


@pytest.mark.parametrize("latency", [0.1, 0.5, 0.7])
def test_the_pose_sensors_see_the_vessel_latency_seconds_late(vessel_fmu, latency):
    whole = math.floor(latency / T + 1e-9)
    rest = latency - whole * T
    pieces = []
    for c in COMMANDS:
        if rest < 1e-12:
            pieces.append([(T, *c), (0.0, 0.0, 0.0)])
        else:
            pieces.append([(T - rest, *c), (0.0, 0.0, 0.0), (T - (T - rest), *c)])
    start = (1.0, -2.0, 0.4)
    with Plant(vessel_fmu, step_size=T) as plant:
        states, sensed = _fly(plant, LoopTiming(T, sensor_latency=latency), start=start)
        ends, marks = _by_hand(plant, pieces, start=start)
    assert np.array_equal(states, ends)  # the interval is split at the pose sample...
    for k in range(len(COMMANDS)):
        j = k - whole  # ...and the pose is the mark of interval j, or the start before t = 0
        pose = marks[j][:3] if j >= 0 else np.array(start)
        assert np.allclose(sensed[k, :3], pose, rtol=0, atol=1e-12), k
        assert np.array_equal(sensed[k, 3:], states[k, 3:])  # the velocities are current


def test_pending_and_in_force_describe_the_delay_line(vessel_fmu):
    with Plant(vessel_fmu, step_size=T) as plant:
        timing = LoopTiming(T, actuation_delay=0.8)
        timing.reset(plant.reset())
        assert timing.pending() == [] and timing.in_force == (0.0, 0.0)
        timing.step(plant, 5.0, 5.0)  # issued at t = 0, acts at 0.8
        assert timing.pending() == [(pytest.approx(0.3), 5.0, 5.0)]
        assert timing.in_force == (0.0, 0.0)
        timing.step(plant, 10.0, -5.0)  # issued at 0.5, acts at 1.3
        assert timing.in_force == (5.0, 5.0)
        assert timing.pending() == [(pytest.approx(0.3), 10.0, -5.0)]
        assert timing.last_issued == (10.0, -5.0)  # issued, not acting yet
        timing.reset(plant.reset())
        assert timing.last_issued == (0.0, 0.0)


@pytest.mark.parametrize(
    "value, message",
    [
        (-0.1, "must be >= 0"),
        (math.nan, "must be finite"),
        (True, "must be a number"),
        ("0.5", "must be a number"),
        (MAX_DELAY + 1, "at most"),
    ],
)
def test_a_bad_delay_is_refused_naming_it(value, message):
    with pytest.raises(ValueError, match=f"actuation_delay = .*{message}"):
        check_delay("actuation_delay", value)


# --- the environment ---------------------------------------------------------------------------

ENV = dict(
    scenario="certified",
    obs_mode="relative",
    sonar_range=5.0,
    n_beams=32,
    thrust_range=(-10.0, 15.0),
)


def _env_run(library_fmu, seed=3, actions=(0, 1, 0, 0, 3, 1, 2, 0, 1, 1), **kwargs):
    env = gym.make(cdrloa.ENV_ID, **ENV, **kwargs)
    obs, info = env.reset(seed=seed)
    rows = [(obs, info)]
    for a in actions:
        obs, _, _, _, info = env.step(a)
        rows.append((obs, info))
    trajectory = env.unwrapped.trajectory
    env.close()
    return rows, trajectory


def test_the_env_under_delay_and_latency_is_the_delay_line_and_the_observation(library_fmu):
    """The env's observations are the pipeline's frames of the sensed state, its outcome that of
    the true state: reproduced here from LoopTiming, measure and ObservationPipeline alone."""
    delay, latency = 0.35, 0.2
    actions = (0, 1, 0, 0, 3, 1, 2, 0, 1, 1)
    rows, trajectory = _env_run(
        library_fmu, actions=actions, actuation_delay=delay, sensor_latency=latency
    )
    scenario = certified_random_scenario(np.random.default_rng(3))
    config = ObservationConfig(
        obs_mode="relative", sonar_range=5.0, n_beams=32, thrust_range=(-10.0, 15.0)
    )
    where = (scenario.obstacle_array(), scenario.goal, scenario.goal_tolerance)
    with Plant(library_fmu, step_size=T, parameters={"disturbance_gain": 0.0}) as plant:
        timing, pipeline = LoopTiming(T, delay, latency), ObservationPipeline(config)
        x, y, psi = scenario.start
        state = np.array(plant.reset(initial_state={"x": x, "y": y, "psi": psi}))
        timing.reset(state)
        obs = pipeline.observe(measure(config, state, *where).sensors)
        assert np.array_equal(obs, rows[0][0])
        for k, a in enumerate(actions):
            state, sensed = timing.step(plant, *pipeline.act(a)[:2])
            obs = pipeline.observe(measure(config, sensed, *where).sensors)
            truth = measure(config, state, *where)
            assert np.array_equal(obs, rows[k + 1][0]), k
            assert rows[k + 1][1]["min_clearance"] == truth.min_clearance
            assert np.array_equal(trajectory[k + 1], state[:3])


def test_drawn_conditions_are_reported_reproducible_and_leave_the_layouts_alone(library_fmu):
    ranges = dict(actuation_delay=(0.0, 0.6), sensor_latency=[0.0, 0.2], disturbance=(0.0, 1.5))
    env = gym.make(cdrloa.ENV_ID, **ENV, **ranges)
    plain = gym.make(cdrloa.ENV_ID, **ENV)
    seen = set()
    for seed in range(6):
        _, info = env.reset(seed=seed)
        _, again = env.reset(seed=seed)
        _, fixed = plain.reset(seed=seed)
        values = tuple(info[k] for k in ("actuation_delay", "sensor_latency", "disturbance_gain"))
        keys = ("actuation_delay", "sensor_latency", "disturbance_gain")
        assert values == tuple(again[k] for k in keys)
        assert 0.0 <= values[0] <= 0.6 and 0.0 <= values[1] <= 0.2 and 0.0 <= values[2] <= 1.5
        assert env.unwrapped.timing.actuation_delay == values[0]
        assert env.unwrapped.plant.get("disturbance_gain") == values[2]
        # the layout is drawn first, so ranges do not change which layout a seed gives
        assert env.unwrapped.scenario == plain.unwrapped.scenario
        assert (fixed["actuation_delay"], fixed["sensor_latency"]) == (0.0, 0.0)
        seen.add(values)
    assert len(seen) == 6
    env.close()
    plain.close()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(actuation_delay=-1.0), "actuation_delay = -1.0 must be >= 0"),
        (dict(sensor_latency=(0.3, 0.1)), r"sensor_latency = \(0.3, 0.1\) must have low <= high"),
        (dict(actuation_delay=(0.1, 0.2, 0.3)), "must be a number or \\[low, high\\]"),
        (dict(disturbance=(0.0, 200.0)), r"disturbance\[1\] = 200.0 must be a bool or a gain"),
    ],
)
def test_bad_conditions_are_refused_at_construction(library_fmu, kwargs, message):
    with pytest.raises(ValueError, match=message):
        gym.make(cdrloa.ENV_ID, **ENV, **kwargs)


def test_the_disturbance_of_a_drawn_gain_is_the_model_s(library_fmu):
    """A drawn gain reaches the FMU: the first interval matches the model with that gain."""
    env = gym.make(cdrloa.ENV_ID, **ENV, disturbance=(0.5, 1.5))
    _, info = env.reset(seed=11)
    gain = info["disturbance_gain"]
    env.step(0)
    model = VesselModel.from_plant(env.unwrapped.plant)
    x, y, psi = env.unwrapped.scenario.start
    expected = model.advance(
        (x, y, psi, 0.0, 0.0, 0.0),
        5.0,
        5.0,
        T,
        disturbance=lambda t: tuple(gain * f for f in eq11_disturbance(t)),
    )
    assert np.allclose(env.unwrapped.plant.state, expected, rtol=0, atol=1e-9)
    env.close()
