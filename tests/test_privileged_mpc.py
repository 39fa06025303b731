"""The privileged model-predictive controller: the teacher the shipped policy is distilled from."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import cdrloa
from cdrloa.control.privileged_mpc import PrivilegedMPC
from cdrloa.control.search import SearchSettings

ENV = dict(
    obs_mode="relative",
    sonar_range=5.0,
    n_beams=32,
    thrust_range=(-10.0, 15.0),
    terminate_on_goal=True,
    terminate_on_collision=True,
)


def _fly(env, controller, seed, options=None):
    obs, _ = env.reset(seed=seed, options=options)
    for _ in range(env.unwrapped.max_steps):
        obs, _, terminated, truncated, info = env.step(controller.predict(obs))
        if terminated or truncated:
            break
    return "collision" if info["collided"] else "success" if info["reached"] else "timeout"


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["certified", "cluttered"])
def test_it_reaches_the_goal_under_a_half_second_delay_and_the_disturbance(library_fmu, scenario):
    env = gym.make(cdrloa.ENV_ID, scenario=scenario, **ENV)
    teacher = PrivilegedMPC.from_env(env)
    options = {"actuation_delay": 0.5, "disturbance": 1.0}
    outcomes = [_fly(env, teacher, 500 + seed, options) for seed in range(6)]
    env.close()
    assert outcomes == ["success"] * 6


def test_it_looks_ahead_through_the_commands_still_pending(library_fmu):
    """With a one-interval delay the decision at t_k acts from t_k+1: the teacher starts its
    search from the state the plant reaches at t_k+1 under the command pending now."""
    env = gym.make(cdrloa.ENV_ID, scenario="certified", **ENV)
    teacher = PrivilegedMPC.from_env(env)
    obs, _ = env.reset(seed=3, options={"actuation_delay": 0.5})
    for action in (0, 1, 0, 0, 1):
        timing, state, now = env.unwrapped.timing, env.unwrapped.plant.state.copy(), 0.0
        ahead = np.array([a[0] for a in teacher._ahead(state, now, timing, (0.0, 0.0, 0.0))])
        obs, *_ = env.step(action)
        # one RK4 step of the model against the FMU's 50 sub-steps: within millimetres
        assert np.abs(ahead - env.unwrapped.plant.state).max() < 5e-3
    env.close()


@pytest.mark.parametrize("delay", [0.25, 0.5])
def test_assuming_the_true_delay_alone_is_being_told_it(library_fmu, delay):
    """Within one interval the command issued last acts from now on, so assuming the true
    delay gives the very scores of the teacher that reads the delay line."""
    env = gym.make(cdrloa.ENV_ID, scenario="certified", **ENV)
    told = PrivilegedMPC.from_env(env, width=16)
    assuming = PrivilegedMPC.from_env(env, width=16, assume_delays=[delay])
    obs, _ = env.reset(seed=4, options={"actuation_delay": delay})
    for action in (0, 1, 2, 3, 1):
        assert np.array_equal(assuming.scores(obs), told.scores(obs))
        obs, *_ = env.step(action)
    env.close()


def test_a_delay_agnostic_teacher_scores_each_action_by_its_mean_over_the_delays(library_fmu):
    env = gym.make(cdrloa.ENV_ID, scenario="cluttered", **ENV)
    each = [PrivilegedMPC.from_env(env, width=16, assume_delays=[d]) for d in (0.0, 0.5)]
    both = PrivilegedMPC.from_env(env, width=16, assume_delays=[0.0, 0.5])
    obs, _ = env.reset(seed=9, options={"actuation_delay": 0.3})
    differ = []
    for action in (0, 0, 1, 3):
        apart = [teacher.scores(obs) for teacher in each]
        assert np.allclose(both.scores(obs), (apart[0] + apart[1]) / 2, rtol=0, atol=1e-12)
        differ.append(not np.array_equal(*apart))
        obs, *_ = env.step(action)
    env.close()
    assert differ == [False, True, True, True]  # at rest under no thrust, the delay is moot


@pytest.mark.slow
def test_a_delay_agnostic_teacher_holds_at_no_delay_and_at_half_a_second(library_fmu):
    env = gym.make(cdrloa.ENV_ID, scenario="certified", **ENV)
    teacher = PrivilegedMPC.from_env(env, assume_delays=[0.0, 0.25, 0.5])
    outcomes = [
        _fly(env, teacher, 700 + seed, {"actuation_delay": delay})
        for delay in (0.0, 0.5)
        for seed in range(6)
    ]
    env.close()
    assert outcomes == ["success"] * 12


def test_every_action_keeps_a_score(library_fmu):
    env = gym.make(cdrloa.ENV_ID, scenario="cluttered", **ENV)
    teacher = PrivilegedMPC.from_env(env, width=16)
    obs, _ = env.reset(seed=8)
    for _ in range(5):
        scores = teacher.scores(obs)
        assert scores.shape == (4,) and np.isfinite(scores).all()
        assert teacher.predict(obs) == int(np.argmin(scores))
        obs, *_ = env.step(teacher.predict(obs))
    env.close()


def test_it_needs_an_episode_and_sane_settings(library_fmu):
    env = gym.make(cdrloa.ENV_ID, scenario="certified", **ENV)
    teacher = PrivilegedMPC.from_env(env)
    with pytest.raises(RuntimeError, match="reset"):
        teacher.scores(np.zeros(env.observation_space.shape, np.float32))
    with pytest.raises(ValueError, match="width = 18 must be a multiple of 4"):
        PrivilegedMPC.from_env(env, width=18)
    with pytest.raises(ValueError, match="max_speed = 0 must be positive"):
        PrivilegedMPC.from_env(env, max_speed=0)
    for assumed, message in (
        ([], "must be a non-empty list"),
        ("0.1", "must be a non-empty list"),
        ([0.0, 0.6], r"must lie within one control interval \(0.5 s\)"),
        ([-0.1], "must be >= 0"),
    ):
        with pytest.raises(ValueError, match=message):
            PrivilegedMPC.from_env(env, assume_delays=assumed)
    with pytest.raises(TypeError, match="truth must be a Truth"):
        inner = env.unwrapped
        PrivilegedMPC(inner.observation_config, teacher.model, 0.5, truth=None)
    env.close()
    assert SearchSettings().width == 32
