"""Port-starboard mirror symmetry: the map of a relative frame and of the actions, checked
against the geometry and against the real vessel FMU, and the refusals."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cdrloa.env import VesselAvoidEnv
from cdrloa.env.mirror import ObservationMirror
from cdrloa.env.observation import ACTIONS, ObservationConfig, frame_from_sensors, measure
from cdrloa.world.layouts import random_scenario
from cdrloa.world.scenario import Scenario


@pytest.mark.parametrize("n_beams", [16, 5])
def test_the_mirror_of_a_relative_frame_reflects_bearing_sway_yaw_rudder_and_beams(n_beams):
    config = ObservationConfig(obs_mode="relative", n_beams=n_beams)
    mirror = config.mirror()
    features = config.features
    frame = np.arange(1.0, config.n_features + 1.0, dtype=np.float32)
    mirrored = dict(zip(features, mirror.observations(frame), strict=True))
    original = dict(zip(features, frame, strict=True))
    for name in ("goal_bearing_sin", "v", "r", "tau_r_prev"):
        assert mirrored[name] == -original[name]
    for name in ("goal_distance", "goal_bearing_cos", "u", "tau_u_prev"):
        assert mirrored[name] == original[name]
    # beam k (angle a_k) reads what the beam at -a_k read
    angles = config.beam_angles
    for k in range(n_beams):
        source = [j for j in range(n_beams) if mirrored[f"sonar_{k}"] == original[f"sonar_{j}"]]
        assert len(source) == 1
        assert math.remainder(angles[source[0]] + angles[k], 2 * math.pi) == pytest.approx(0.0)
    # the actions keep their thrust change and swap the rudder
    for a, b in enumerate(mirror.action_order):
        assert ACTIONS[b] == (ACTIONS[a][0], -ACTIONS[a][1])
    # twice is the identity, also on a stack of frames
    stack = np.random.default_rng(0).normal(size=(3, 4, config.n_features)).astype(np.float32)
    np.testing.assert_array_equal(mirror.observations(mirror.observations(stack)), stack)
    np.testing.assert_array_equal(mirror.actions(mirror.actions([0, 1, 2, 3])), [0, 1, 2, 3])


def test_a_scenario_reflected_in_its_start_line_is_seen_mirrored_from_the_start():
    """Scenario.mirrored for any start pose: on the start's centre line (which the reflection
    keeps), heading along it, the sonar and goal sensors read the mirror image of the
    original's; and reflecting twice gives the scenario back."""
    config = ObservationConfig(obs_mode="relative")
    mirror = config.mirror()
    for seed in range(5):
        rng = np.random.default_rng(seed)
        base = random_scenario(rng)  # obstacles around the line from the origin to the goal
        heading = math.atan2(base.goal[1], base.goal[0]) + rng.uniform(-0.3, 0.3)
        start = (rng.uniform(-3, 3), rng.uniform(-3, 3), heading)
        scenario = Scenario(
            name="moved",
            start=start,
            obstacles=tuple((o.x + start[0], o.y + start[1], o.radius) for o in base.obstacles),
            goal=(base.goal[0] + start[0], base.goal[1] + start[1]),
        )
        reflected = scenario.mirrored()
        assert reflected.start == scenario.start and reflected.name == "moved-mirrored"
        twice = reflected.mirrored()
        np.testing.assert_allclose(twice.obstacle_array(), scenario.obstacle_array(), atol=1e-12)
        np.testing.assert_allclose(twice.goal, scenario.goal, atol=1e-12)
        seen = 0
        for ahead in np.linspace(0.0, 6.0, 13):
            x, y, psi = start
            state = (x + ahead * math.cos(psi), y + ahead * math.sin(psi), psi, 0.4, 0.0, 0.0)
            frames = []
            for sc in (scenario, reflected):
                sensors = measure(config, state, sc.obstacle_array(), sc.goal, sc.goal_tolerance)
                frames.append(frame_from_sensors(config, sensors.sensors, 0.0, 0.0))
            np.testing.assert_allclose(mirror.observations(frames[0]), frames[1], atol=1e-9)
            seen += frames[0][8:].min() < 1.0
        assert seen >= 3  # beams saw obstacles on the way


def test_the_mirrored_world_driven_by_the_mirrored_actions_gives_the_mirrored_observations():
    """The symmetry the augmentation relies on, on the real FMU: two envs, one in a layout and
    one in its reflection, the second given each action with the rudder swapped, observe
    mirror images of each other and get the same rewards, step for step."""
    kwargs = dict(scenario="random", obs_mode="relative", reward="goal", thrust_range=(-10.0, 15.0))
    env, twin = VesselAvoidEnv(**kwargs), VesselAvoidEnv(**kwargs)
    mirror = env.observation_mirror
    rng = np.random.default_rng(4)
    try:
        steps = 0
        for layout in range(3):
            scenario = random_scenario(np.random.default_rng(layout))
            obs, _ = env.reset(options={"scenario": scenario})
            twin_obs, _ = twin.reset(options={"scenario": scenario.mirrored()})
            for action in rng.integers(0, 4, size=40):
                np.testing.assert_allclose(mirror.observations(obs), twin_obs, rtol=0, atol=1e-9)
                obs, reward, end, cut, _ = env.step(int(action))
                twin_obs, twin_reward, twin_end, twin_cut, _ = twin.step(
                    int(mirror.actions(action))
                )
                assert twin_reward == pytest.approx(reward, rel=1e-9, abs=1e-9)
                assert (twin_end, twin_cut) == (end, cut)
                steps += 1
                if end or cut:
                    break
            # the vessel really went somewhere off the centre line
            assert np.ptp(env.trajectory[:, 1]) > 0.5
            np.testing.assert_allclose(twin.trajectory[:, 1], -env.trajectory[:, 1], atol=1e-9)
        assert steps >= 60
    finally:
        env.close()
        twin.close()


def test_the_paper_observation_has_no_mirror():
    with pytest.raises(ValueError, match=r"obs_mode = 'paper' has no mirror symmetry"):
        ObservationConfig(obs_mode="paper").mirror()
    env = VesselAvoidEnv()
    try:
        assert env.observation_mirror is None
    finally:
        env.close()


@pytest.mark.parametrize(
    "order, signs, actions, match",
    [
        ((0, 0, 2), (1, 1, 1), (0,), r"feature_order \(0, 0, 2\) is not a permutation"),
        ((1, 2, 0), (1, 1, 1), (0,), r"feature_order \(1, 2, 0\) does not map back"),
        ((1, 0, 2), (1, 1), (0,), r"feature_signs \(1, 1\) must be 3 values of \+1 or -1"),
        ((1, 0, 2), (1, 1, 0.5), (0,), r"feature_signs .* must be 3 values"),
        ((1, 0, 2), (-1, 1, 1), (0,), r"feature_signs \(-1, 1, 1\) differ between features"),
        ((1, 0, 2), (1, 1, 1), (1, 2, 0), r"action_order \(1, 2, 0\) is not a permutation"),
    ],
)
def test_a_map_that_is_not_a_reflection_is_refused_by_name(order, signs, actions, match):
    with pytest.raises(ValueError, match=r"ObservationMirror: .*" + match):
        ObservationMirror(order, signs, actions)


def test_a_frame_of_another_width_is_refused():
    mirror = ObservationConfig(obs_mode="relative").mirror()
    with pytest.raises(ValueError, match=r"obs has shape \(4, 9\); the mirror maps 24 features"):
        mirror.observations(np.zeros((4, 9)))
