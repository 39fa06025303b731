"""The privileged planner + tracker ceiling, closed loop with the real vessel FMU."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import cdrloa
from cdrloa.control.tracker import PathTrackerController
from cdrloa.training.evaluation import evaluate
from cdrloa.world.scenario import Obstacle, Scenario, paper_scenario
from cdrloa.world.sets import HELD_OUT_TAG, TUNING_TAG, certified_set, tuning_scenarios

# the environments here run on the session's FMU, not build/Vessel.fmu in the checkout
pytestmark = pytest.mark.usefixtures("library_fmu")


def fly(env, controller, scenario):
    """One full episode (50 steps); (first step in the goal disc or None, collided, steps)."""
    obs, _ = env.reset(options={"scenario": scenario})
    first, collided, steps, done = None, False, 0, False
    while not done:
        obs, _, terminated, truncated, info = env.step(controller.predict(obs))
        steps += 1
        done = terminated or truncated
        first = steps if first is None and info["reached"] else first
        collided |= info["collided"]
    return first, collided, steps


@pytest.mark.parametrize("disturbance", [False, True], ids=["calm", "disturbed"])
def test_the_tracker_solves_the_paper_scenario(disturbance):
    env = gym.make(cdrloa.ENV_ID, disturbance=disturbance)
    controller = PathTrackerController.from_env(env)
    (result,) = evaluate(env, controller.predict, [0], keep_arrays=True)
    assert result.success and result.first_reach_step <= 40
    assert controller.plan.solvable and controller.plan.margin == 1.0
    # the four actions only: thrust in 5 N steps, rudder hard over
    assert set(np.unique(result.controls[:, 1])) <= {-5.0, 5.0}
    # it keeps station at the goal for the rest of the episode
    assert result.final_distance < 2 * env.unwrapped.scenario.goal_tolerance
    env.close()


@pytest.mark.parametrize("obs_mode", ["paper", "relative"])
def test_the_tracker_solves_certified_scenarios_in_both_obs_modes(obs_mode):
    env = gym.make(cdrloa.ENV_ID, obs_mode=obs_mode, disturbance=True)
    controller = PathTrackerController.from_env(env)
    for scenario in tuning_scenarios(6, seed=1):
        first, collided, steps = fly(env, controller, scenario)
        assert first is not None and not collided and steps == 50, scenario.name
        assert controller.plan.solvable
    env.close()


def test_an_env_drawing_certified_scenarios_each_episode():
    env = gym.make(cdrloa.ENV_ID, scenario="certified", obs_mode="relative")
    controller = PathTrackerController.from_env(env)
    results = evaluate(env, controller.predict, range(4))
    assert all(r.success for r in results)
    env.reset(seed=0)
    first = env.unwrapped.scenario
    env.reset(seed=1)
    assert first.name == "certified" and env.unwrapped.scenario != first
    env.close()


def test_the_observation_mode_does_not_change_the_run():
    """Only tau_u_prev is read from the observation; the rest is the true state."""
    runs = []
    for obs_mode in ("paper", "relative"):
        env = gym.make(cdrloa.ENV_ID, obs_mode=obs_mode)
        fly(env, PathTrackerController.from_env(env), paper_scenario())
        runs.append(env.unwrapped.trajectory.copy())
        env.close()
    np.testing.assert_array_equal(*runs)


def test_it_replans_at_every_reset():
    env = gym.make(cdrloa.ENV_ID)
    controller = PathTrackerController.from_env(env)
    a, b = tuning_scenarios(2, seed=2)
    fly(env, controller, a)
    plan_a, trajectory_a = controller.plan, env.unwrapped.trajectory.copy()
    assert controller.progress > 0.0
    fly(env, controller, b)
    assert controller.plan is not plan_a
    fly(env, controller, a)  # the same scenario again: the same plan and the same run
    np.testing.assert_array_equal(controller.plan.waypoints, plan_a.waypoints)
    np.testing.assert_array_equal(env.unwrapped.trajectory, trajectory_a)
    env.close()


def test_a_gap_is_threaded_with_a_berth_that_fits():
    """A fence across the route with a 2.4 m gap: going round is far longer than an episode,
    so the tracker takes the widest margin that passes the gap (< 1.2 m) and gets through."""
    ys = [side * (1.2 + 1.6 + 2.4 * k) for side in (1, -1) for k in range(8)]
    scenario = Scenario("gap", (0.0, 0.0, 0.0), (12.0, 0.0), tuple(Obstacle(6.0, y) for y in ys))
    env = gym.make(cdrloa.ENV_ID)
    controller = PathTrackerController.from_env(env)
    first, collided, _ = fly(env, controller, scenario)
    assert first is not None and not collided
    assert controller.plan.margin == 1.0 and controller.plan.length < 12.0
    env.close()


def test_the_tuning_stream_is_disjoint_from_the_held_out_one():
    assert TUNING_TAG != HELD_OUT_TAG
    a, b = tuning_scenarios(3, seed=0), tuning_scenarios(3, seed=0)
    assert a == b and [s.name for s in a] == ["tuning-0-0", "tuning-0-1", "tuning-0-2"]

    assert not {s.obstacles for s in a} & {s.obstacles for s in certified_set(20, 0)}


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"lookahead": -1.0}, "lookahead = -1.0 must be >= 0"),
        ({"yaw_damping": float("nan")}, "yaw_damping = nan must be finite"),
        ({"margins": ()}, "must hold at least one margin"),
        ({"margins": (0.5, -0.1)}, "margins = -0.1 must be >= 0"),
        ({"margins": 0.5}, "margins = 0.5 must be a sequence"),
        ({"cruise_thrust": "20"}, "cruise_thrust = '20' must be a number"),
    ],
)
def test_bad_settings_are_named(kwargs, message):
    env = gym.make(cdrloa.ENV_ID)
    with pytest.raises(ValueError, match=message):
        PathTrackerController.from_env(env, **kwargs)
    env.close()


def test_predict_before_reset_says_so():
    env = gym.make(cdrloa.ENV_ID)
    with pytest.raises(RuntimeError, match="reset"):
        PathTrackerController.from_env(env).predict(np.zeros(env.observation_space.shape))
    env.close()
