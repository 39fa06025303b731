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
    with pytest.raises(TypeError, match="truth must be a Truth"):
        inner = env.unwrapped
        PrivilegedMPC(inner.observation_config, teacher.model, 0.5, truth=None)
    env.close()
    assert SearchSettings().width == 32
