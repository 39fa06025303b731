"""cdrloa.env.observation: sensors on hand-computed layouts, frame layout, stacking, thrust
integration, clear errors, and that it alone reproduces the env's observations bit for bit."""

from __future__ import annotations

import math
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

import cdrloa
from cdrloa import env as env_module
from cdrloa.env.observation import (
    ACTIONS,
    PAPER_FEATURES,
    PAPER_SENSORS,
    RELATIVE_FEATURES,
    RELATIVE_SENSORS,
    FrameStack,
    ObservationConfig,
    ObservationPipeline,
    apply_action,
    frame_from_sensors,
    measure,
)
from cdrloa.plant import Plant

# anything that makes an env or a plant without a path runs on the session's FMU
pytestmark = pytest.mark.usefixtures("library_fmu")

PAPER = ObservationConfig()
# beams astern, starboard, ahead, port
FOUR_BEAMS = ObservationConfig(obs_mode="relative", n_beams=4)
FAR_GOAL = (100.0, 0.0)


def obstacles(*rows) -> np.ndarray:
    return np.array(rows, dtype=float).reshape(-1, 3)


def state(x=0.0, y=0.0, psi=0.0, u=0.0, v=0.0, r=0.0):
    return (x, y, psi, u, v, r)


# --- sensors -------------------------------------------------------------------------------


@pytest.mark.parametrize("x, sigma", [(0.0, 0.0), (0.19, 0.0), (0.21, 1.0), (3.0, 1.0), (8.5, 0.0)])
def test_sonar_flag_is_set_when_a_surface_is_within_r_d(x, sigma):
    # obstacle surface at 3.2 m ahead of the origin: sigma flips once it is closer than 3 m
    m = measure(PAPER, state(x=x), obstacles((4.0, 0.0, 0.8)), FAR_GOAL, 1.6)
    assert m.sigma == sigma and m.sensors[0] == sigma


def test_beam_ranges_reach_the_first_surface_in_the_body_frame():
    layout = obstacles((2.0, 0.0, 0.5), (0.0, 2.5, 0.5))  # ahead at 1.5 m, port at 2 m
    m = measure(FOUR_BEAMS, state(), layout, FAR_GOAL, 1.6)
    np.testing.assert_allclose(m.sensors[5:], [3.0, 3.0, 1.5, 2.0], atol=1e-12)
    # turned to face +y, the port obstacle is ahead and the other one to starboard
    m = measure(FOUR_BEAMS, state(psi=math.pi / 2), layout, FAR_GOAL, 1.6)
    np.testing.assert_allclose(m.sensors[5:], [3.0, 1.5, 2.0, 3.0], atol=1e-12)


def test_beams_read_zero_inside_a_disc_and_miss_what_is_behind_them():
    inside = measure(FOUR_BEAMS, state(), obstacles((0.2, 0.0, 0.5)), FAR_GOAL, 1.6)
    np.testing.assert_array_equal(inside.sensors[5:], [0.0, 0.0, 0.0, 0.0])
    behind = measure(FOUR_BEAMS, state(), obstacles((-2.0, 0.0, 0.5)), FAR_GOAL, 1.6)
    np.testing.assert_allclose(behind.sensors[5:], [1.5, 3.0, 3.0, 3.0], atol=1e-12)


def test_no_obstacles_means_nothing_detected_and_nothing_hit():
    m = measure(FOUR_BEAMS, state(), obstacles(), FAR_GOAL, 1.6)
    np.testing.assert_array_equal(m.sensors[5:], [3.0] * 4)
    assert m.sigma == 0.0 and m.min_clearance == math.inf and not m.collided


def test_outcome_clearance_collision_and_goal():
    layout = obstacles((3.0, 0.0, 0.8), (0.0, -10.0, 0.8))
    m = measure(PAPER, state(x=1.5), layout, (1.5, 1.0), 1.6)
    assert m.min_clearance == pytest.approx(1.5 - 1.6)  # collides closer than 2 r_0
    assert m.collided and m.reached and m.distance_to_goal == pytest.approx(1.0)
    m = measure(PAPER, state(), layout, (1.6, 0.0), 1.6)
    assert m.min_clearance == pytest.approx(1.4) and not m.collided
    assert not m.reached  # the goal disc is open: exactly 2 r_0 away is not in it


def test_sensors_keep_psi_and_the_bearing_unwrapped():
    psi = 2.0 * math.pi + 0.5
    paper = measure(PAPER, state(1.0, 2.0, psi, 0.3, -0.1, 0.05), obstacles(), (1.0, 12.0), 1.6)
    assert paper.sensors.dtype == np.float64
    assert paper.sensors.tolist() == [0.0, 0.3, -0.1, 0.05, 1.0, 2.0, psi]
    relative = measure(FOUR_BEAMS, state(1.0, 2.0, psi), obstacles(), (1.0, 12.0), 1.6)
    assert relative.sensors[0] == 10.0 and relative.sensors[1] == math.pi / 2 - psi


# --- frames and the stack ------------------------------------------------------------------


@pytest.mark.parametrize(
    "psi, wrapped",
    [
        (0.3, 0.3),
        (1.5 * math.pi, -0.5 * math.pi),
        (-1.5 * math.pi, 0.5 * math.pi),
        (math.pi, -math.pi),
        (4.0 * math.pi + 1.0, 1.0),
    ],
)
def test_paper_frame_wraps_psi_to_minus_pi_pi(psi, wrapped):
    frame = frame_from_sensors(PAPER, np.array([0, 0, 0, 0, 0, 0, psi]), 0.0, 0.0)
    assert frame[PAPER_FEATURES.index("psi")] == pytest.approx(wrapped, abs=1e-12)
    assert -math.pi <= frame[6] < math.pi


def test_paper_frame_layout():
    sensors = np.array([1.0, 0.5, -0.2, 0.1, 3.0, 4.0, 0.25])
    frame = frame_from_sensors(PAPER, sensors, 15.0, -5.0)
    assert frame.dtype == np.float64
    assert frame.tolist() == [1.0, 0.5, -0.2, 0.1, 3.0, 4.0, 0.25, 15.0, -5.0]


def test_relative_frame_layout():
    config = ObservationConfig(obs_mode="relative", n_beams=3, sonar_range=2.0)
    bearing = 2.5
    sensors = np.array([7.0, bearing, 0.5, -0.2, 0.1, 2.0, 1.0, 0.0])
    frame = frame_from_sensors(config, sensors, 10.0, 5.0)
    assert config.features == (*RELATIVE_FEATURES, "sonar_0", "sonar_1", "sonar_2")
    expected = [7.0, math.sin(bearing), math.cos(bearing), 0.5, -0.2, 0.1, 10.0, 5.0, 1.0, 0.5, 0.0]
    assert frame.tolist() == expected


def test_frame_rejects_sensors_of_the_other_mode():
    with pytest.raises(ValueError, match=r"shape \(7,\); relative mode wants \(9,\)"):
        frame_from_sensors(FOUR_BEAMS, np.zeros(7), 0.0, 0.0)


def test_stack_is_newest_first_and_zero_padded():
    stack = FrameStack(3, 2)
    stack.push(np.array([1.0, 1.5]))
    assert stack.array.tolist() == [[1.0, 1.5], [0.0, 0.0], [0.0, 0.0]]
    for k in (2.0, 3.0, 4.0):
        stack.push(np.array([k, k + 0.5]))
    assert stack.array.tolist() == [[4.0, 4.5], [3.0, 3.5], [2.0, 2.5]]  # the oldest dropped
    assert stack.array.dtype == np.float32
    stack.push(np.array([0.1, 1e-40]))  # stored as float32
    assert stack.array[0].tolist() == [np.float32(0.1), np.float32(1e-40)]
    stack.reset()
    assert not stack.array.any()


def test_pipeline_pairs_each_state_with_the_thrusts_that_led_to_it():
    p = ObservationPipeline(PAPER)
    s0 = np.array([0.0, 0, 0, 0, 1.0, 2.0, 0.0])
    first = p.observe(s0)
    assert first.shape == (4, 9) and first[0].tolist() == [0, 0, 0, 0, 1, 2, 0, 0, 0]
    assert p.act(1) == (5.0, -5.0, False) and (p.tau_u, p.tau_r) == (5.0, -5.0)
    second = p.observe(s0)
    assert second[0, 7:].tolist() == [5.0, -5.0] and second[1].tolist() == first[0].tolist()
    second[:] = 99.0  # a copy: the caller cannot corrupt the stack
    assert p.observe(s0)[1, 7] == 5.0
    p.reset()
    assert (p.tau_u, p.tau_r) == (0.0, 0.0) and not p.observe(s0)[1:].any()


# --- actions --------------------------------------------------------------------------------


def test_action_table():
    assert ACTIONS == ((1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0))
    assert env_module.ACTIONS is ACTIONS and env_module.PAPER_FEATURES is PAPER_FEATURES
    assert [apply_action(PAPER, a, 10.0) for a in range(4)] == [
        (15.0, 5.0, False),
        (15.0, -5.0, False),
        (5.0, 5.0, False),
        (5.0, -5.0, False),
    ]


@pytest.mark.parametrize(
    "action, before, after, saturated",
    [
        (0, 25.0, 30.0, False),
        (0, 28.0, 30.0, True),
        (1, 30.0, 30.0, True),
        (2, -5.0, -10.0, False),
        (3, -8.0, -10.0, True),
        (2, -10.0, -10.0, True),
    ],
)
def test_thrust_saturates_at_both_limits(action, before, after, saturated):
    assert apply_action(PAPER, action, before)[::2] == (after, saturated)


def test_pipeline_thrust_runs_up_to_the_limit_and_stays():
    p = ObservationPipeline(ObservationConfig(delta_thrust=4.0, thrust_range=(-6.0, 10.0)))
    assert [p.act(0)[::2] for _ in range(4)] == [(4, False), (8, False), (10, True), (10, True)]
    assert [p.act(3)[0] for _ in range(5)] == [6, 2, -2, -6, -6]


@pytest.mark.parametrize("action", [4, -1, 1.0, "0", None])
def test_bad_actions_are_named(action):
    with pytest.raises(ValueError, match=rf"action = {action!r} must be an integer in \[0, 4\)"):
        apply_action(PAPER, action, 0.0)


# --- configuration --------------------------------------------------------------------------


def test_config_derived_sizes_and_names():
    assert (PAPER.frames, PAPER.n_sensors, PAPER.n_features) == (4, 7, 9)
    assert PAPER.sensor_names == PAPER_SENSORS and PAPER.features == PAPER_FEATURES
    config = ObservationConfig(obs_mode="relative", n_beams=5, history=0)
    assert (config.frames, config.n_sensors, config.n_features) == (1, 10, 13)
    assert config.sensor_names == (*RELATIVE_SENSORS, *(f"range_{k}" for k in range(5)))
    np.testing.assert_allclose(config.beam_angles, -math.pi + np.arange(5) * 2 * math.pi / 5)
    assert config.beam_angles[0] == -math.pi and not config.beam_angles.flags.writeable


def test_config_normalises_its_values():
    config = ObservationConfig(history=np.int64(2), sonar_range=3, thrust_range=[-10, 30])
    assert config.history == 2 and isinstance(config.history, int)
    assert config.thrust_range == (-10.0, 30.0) and isinstance(config.sonar_range, float)
    assert config == ObservationConfig(history=2) and hash(config) == hash(
        ObservationConfig(history=2)
    )


def test_feature_bounds():
    config = ObservationConfig(thrust_range=(-20.0, 15.0), rudder_moment=2.0)
    low, high, scale = config.feature_bounds()
    assert low.dtype == high.dtype == scale.dtype == np.float32 and low.shape == (9,)
    tau = PAPER_FEATURES.index("tau_u_prev")
    assert (low[tau], high[tau], scale[tau]) == (-20.0, 15.0, 20.0)
    assert (low[tau + 1], high[tau + 1], scale[tau + 1]) == (-2.0, 2.0, 2.0)
    low, high, _ = FOUR_BEAMS.feature_bounds()
    assert low[-4:].tolist() == [0.0] * 4 and high[-4:].tolist() == [1.0] * 4


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"obs_mode": "pixels"}, "obs_mode = 'pixels' must be 'paper' or 'relative'"),
        ({"history": -1}, "history = -1 must be an integer >= 0"),
        ({"history": 1.5}, "history = 1.5 must be an integer >= 0"),
        ({"n_beams": 0}, "n_beams = 0 must be an integer >= 1"),
        ({"n_beams": math.inf}, "n_beams = inf must be an integer >= 1"),
        ({"sonar_range": 0.0}, "sonar_range = 0.0 must be positive"),
        ({"delta_thrust": math.nan}, "delta_thrust = nan must be finite"),
        ({"rudder_moment": "five"}, "rudder_moment = 'five' must be a number"),
        ({"thrust_range": (5.0, 30.0)}, r"thrust_range = \(5.0, 30.0\) must be finite"),
        ({"thrust_range": (-10.0, math.nan)}, r"thrust_range = \(-10.0, nan\)"),
        ({"thrust_range": (-1.0, 0.0, 1.0)}, r"thrust_range = \(-1.0, 0.0, 1.0\)"),
    ],
)
def test_bad_config_is_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ObservationConfig(**kwargs)


# --- the module alone reproduces the env ----------------------------------------------------


def sense(config, scenario, s):
    return measure(config, s, scenario.obstacle_array(), scenario.goal, scenario.goal_tolerance)


@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"disturbance": True},
        {"obs_mode": "relative", "disturbance": True},
        {"obs_mode": "relative", "scenario": "random"},
        {"scenario": "random", "disturbance": 0.5, "history": 1, "thrust_range": (-5.0, 10.0)},
    ],
    ids=["paper", "paper-disturbed", "relative-disturbed", "relative-random", "paper-random"],
)
def test_pipeline_over_an_own_plant_reproduces_the_env_bit_for_bit(kwargs):
    """The closed loop a validator or the C runtime runs: plant, measure, pipeline."""
    env = gym.make(cdrloa.ENV_ID, **kwargs)
    inner = env.unwrapped
    config = inner.observation_config
    pipeline, saturated = ObservationPipeline(config), []
    actions = np.random.default_rng(5).choice(4, size=(3, inner.max_steps), p=[0.4, 0.3, 0.2, 0.1])
    with Plant(
        step_size=inner.control_interval, parameters={"disturbance_gain": inner.disturbance_gain}
    ) as plant:
        for episode, episode_actions in enumerate(actions):
            obs, info = env.reset(seed=episode)
            scenario = inner.scenario
            sx, sy, spsi = scenario.start
            s = plant.reset(initial_state={"x": sx, "y": sy, "psi": spsi})

            pipeline.reset()
            m = sense(config, scenario, s)
            own = pipeline.observe(m.sensors)
            for t, action in enumerate(episode_actions):
                assert own.dtype == obs.dtype and np.array_equal(own, obs), (episode, t)
                np.testing.assert_array_equal(m.sensors, info["sensors"])
                assert (m.distance_to_goal, m.min_clearance, m.collided, m.reached, m.sigma) == (
                    info["distance_to_goal"],
                    info["min_clearance"],
                    info["collided"],
                    info["reached"],
                    info["sonar"],
                )
                assert (pipeline.tau_u, pipeline.tau_r) == (info["tau_u"], info["tau_r"])
                tau_u, tau_r, sat = pipeline.act(action)
                saturated.append(sat)
                s = plant.step(tau_u, tau_r)
                m = sense(config, scenario, s)
                own = pipeline.observe(m.sensors)
                obs, _, _, _, info = env.step(int(action))
                assert sat == info["thrust_saturated"]
                assert (info["u"], info["v"]) == (s[3], s[4])
            assert np.array_equal(own, obs)
    env.close()
    assert any(saturated)  # the loop did exercise the thrust limit


def test_the_module_needs_no_plant_no_gymnasium_env_and_no_torch():
    code = (
        "import sys, cdrloa.env.observation; "
        "print(sorted(m for m in sys.modules if m.startswith(('cdrloa', 'fmpy', 'torch'))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == [
        "['cdrloa',",
        "'cdrloa.env',",
        "'cdrloa.env.mirror',",
        "'cdrloa.env.observation',",
        "'cdrloa.util',",
        "'cdrloa.util.checks',",
        "'cdrloa.util.shadowing',",  # cdrloa.env checks the package is not a shadowing folder
        "'cdrloa.world',",
        "'cdrloa.world.geometry']",
    ]
