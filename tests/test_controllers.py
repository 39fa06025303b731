"""The classical controllers: the rule-based floor, sensible on the paper scenario, and the
model-predictive baseline, both using only what they observe."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import cdrloa
from cdrloa.control.mpc import ModelPredictiveController
from cdrloa.control.rule_based import RuleBasedController
from cdrloa.training.evaluation import evaluate, run_episode, success_rate
from cdrloa.world.scenario import Scenario, paper_scenario
from cdrloa.world.sets import parse_scenarios

# the environments here run on the session's FMU, not build/Vessel.fmu in the checkout
pytestmark = pytest.mark.usefixtures("library_fmu")

PORT, STARBOARD = 0, 1  # ACTIONS[0] = (+thrust, +rudder), ACTIONS[1] = (+thrust, -rudder)


def relative_env(**kwargs):
    return gym.make(cdrloa.ENV_ID, scenario="random", obs_mode="relative", **kwargs)


def test_rule_based_controller_solves_the_calm_paper_scenario():
    env = gym.make(cdrloa.ENV_ID)
    (result,) = evaluate(env, RuleBasedController.from_env(env).predict, [0], keep_arrays=True)
    assert result.success and result.first_reach_step <= 50
    assert result.trajectory.shape == (51, 3) and result.controls.shape == (50, 2)
    assert set(np.unique(result.controls[:, 1])) == {-5.0, 5.0}  # the paper's rudder moments
    _, _, _, u, v, _ = env.unwrapped.plant.state  # the episode's final state
    assert result.terminal_speed == abs(u) + abs(v) > 0.0
    env.close()


def test_rule_based_controller_in_relative_mode_on_random_scenarios():
    env = relative_env()
    controller = RuleBasedController.from_env(env)
    results = evaluate(env, controller.predict, range(30))
    rate = success_rate(results)
    assert 0.1 <= rate < 1.0  # a floor, not a solution: the learned policy has room to beat it
    assert np.mean([r.reached for r in results]) > rate - 1e-9
    env.close()


def test_rule_based_controller_with_few_beams():
    """With 4 beams (astern, starboard, ahead, port) the only beam less than 90 degrees off the
    bow is the one dead ahead, so neither side has a beam to compare: the controller must still
    decide (no empty-array crash), turn when the beam ahead has an echo, steer for the goal
    otherwise, and so reach the goal in most episodes."""
    env = relative_env(n_beams=4)
    controller = RuleBasedController.from_env(env)
    results = evaluate(env, controller.predict, range(10))
    assert [r.steps for r in results] == [env.unwrapped.max_steps] * 10  # T_c, no early stop
    assert np.mean([r.reached for r in results]) >= 0.5

    obs, beam = _blank_obs(env)
    assert controller.predict(obs) == STARBOARD  # the goal lies to starboard
    obs[0, beam(0.0)] = 0.3  # an echo dead ahead: turn away, whatever the goal bearing
    assert controller.predict(obs) == PORT
    env.close()


def test_rule_based_controller_with_four_beams_turns_away_from_the_nearer_abeam_echo():
    """With 4 beams no side beam lies ahead of abeam, so the side comparison uses the abeam
    beams: an echo ahead with a nearer one to port turns to starboard, and vice versa. (Before
    the fix both sides read "nothing" and it always turned to port.)"""
    env = relative_env(n_beams=4)
    controller = RuleBasedController.from_env(env)
    obs, beam = _blank_obs(env)
    obs[0, beam(0.0)] = 0.5
    obs[0, beam(math.pi / 2)] = 0.4  # port abeam is nearer
    assert controller.predict(obs) == STARBOARD
    obs[0, beam(math.pi / 2)], obs[0, beam(-math.pi / 2)] = 1.0, 0.4  # starboard is nearer
    assert controller.predict(obs) == PORT
    obs[0, beam(0.0)] = 1.0  # nothing ahead: an abeam echo alone does not make it turn
    assert controller.predict(obs) == STARBOARD  # the goal lies to starboard
    env.close()


def test_rule_based_controller_reacts_at_three_metres_on_a_longer_sonar():
    """On a 5 m sonar an echo ahead at 4 m is not yet one to turn from (the rule keeps its
    3 m reaction distance, the paper's r_d); at 2.5 m it is."""
    env = relative_env(n_beams=32, sonar_range=5.0)
    controller = RuleBasedController.from_env(env)
    obs, beam = _blank_obs(env)
    obs[0, beam(0.0)] = 4.0 / 5.0
    assert controller.predict(obs) == STARBOARD  # toward the goal
    obs[0, beam(0.0)] = 2.5 / 5.0
    assert controller.predict(obs) == PORT  # away from the echo
    assert RuleBasedController.from_env(env, react_range=5.0).predict(obs) == PORT
    obs[0, beam(0.0)] = 4.0 / 5.0
    assert RuleBasedController.from_env(env, react_range=5.0).predict(obs) == PORT  # reaches 5 m
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(ValueError, match="react_range"):
            RuleBasedController.from_env(env, react_range=bad)
    env.close()


@pytest.mark.parametrize("n_beams", [16, 8, 6])
def test_rule_based_controller_decides_as_before_with_side_beams_ahead(n_beams):
    """Where each side has a beam ahead of abeam (16 beams, the default, and 8 or 6), the rule
    decides exactly as the committed results' rule did: random observations, both rules."""
    env = relative_env(n_beams=n_beams)
    controller = RuleBasedController.from_env(env)
    f = {name: i for i, name in enumerate(env.unwrapped.features)}
    beams = [f[f"sonar_{k}"] for k in range(n_beams)]
    angles = env.unwrapped.beam_angles
    rng = np.random.default_rng(7)
    obs = env.reset(seed=0)[0]
    frame = obs[0]
    for _ in range(500):
        frame[beams] = np.where(rng.random(n_beams) < 0.6, 1.0, rng.uniform(0, 1, n_beams))
        bearing = rng.uniform(-math.pi, math.pi)
        frame[f["goal_bearing_sin"]] = np.sin(bearing)
        frame[f["goal_bearing_cos"]] = np.cos(bearing)
        frame[f["tau_u_prev"]] = rng.choice([-10.0, 0.0, 10.0, 15.0, 20.0, 30.0])
        assert controller.predict(obs) == _committed_rule(frame, f, beams, angles)
    env.close()


def _committed_rule(frame, f, beams, angles) -> int:
    """RuleBasedController's relative-mode decision as committed before the 4-beam fix."""
    ranges = frame[beams]
    ahead = np.abs(angles) < math.pi / 2
    if np.any(ranges[ahead] < 1.0):
        left = ranges[ahead & (angles > 0)].min(initial=np.inf)
        port = left >= ranges[ahead & (angles < 0)].min(initial=np.inf)
    else:
        port = math.atan2(frame[f["goal_bearing_sin"]], frame[f["goal_bearing_cos"]]) > 0
    if frame[f["tau_u_prev"]] < 15.0:
        return 0 if port else 1
    return 2 if port else 3


def _blank_obs(env):
    """A first observation with no echo, the goal to starboard and the thrust below cruise
    (so the actions with +thrust); and the sonar feature of the beam nearest an angle."""
    features = env.unwrapped.features
    angles = env.unwrapped.beam_angles
    sonar = [features.index(f"sonar_{k}") for k in range(len(angles))]

    def beam(angle: float) -> int:
        return sonar[int(np.argmin(np.abs(np.angle(np.exp(1j * (angles - angle))))))]

    obs = env.reset(seed=0)[0].copy()
    obs[0, sonar] = 1.0
    obs[0, features.index("goal_bearing_sin")], obs[0, features.index("goal_bearing_cos")] = -1, 0
    obs[0, features.index("tau_u_prev")] = 0.0
    return obs, beam


# --- ModelPredictiveController ----------------------------------------------------------------


def fly(env, controller, scenario: Scenario) -> dict:
    """One episode of 50 steps on ``scenario``: when the goal was first entered, the least
    clearance and whether it ever collided."""
    obs, info = env.reset(options={"scenario": scenario})
    first_reach, clearance, collided, actions = None, math.inf, False, []
    for step in range(1, env.unwrapped.max_steps + 1):
        actions.append(controller.predict(obs))
        obs, _, _, _, info = env.step(actions[-1])
        if info["reached"] and first_reach is None:
            first_reach = step
        clearance = min(clearance, info["min_clearance"])
        collided |= info["collided"]
    return {
        "first_reach": first_reach,
        "clearance": clearance,
        "collided": collided,
        "actions": actions,
    }


def test_model_predictive_controller_refuses_paper_mode():
    env = gym.make(cdrloa.ENV_ID)  # paper mode: a binary sigma, no beams, no goal bearing
    with pytest.raises(ValueError, match="obs_mode='relative'.*'paper'"):
        ModelPredictiveController.from_env(env)
    env.close()


@pytest.mark.parametrize(
    "name, value",
    [
        ("max_speed", 0.0),
        ("max_speed", math.nan),
        ("horizon", 0),
        ("horizon", 2.5),
        ("width", True),
        ("margin", -0.1),
        ("w_clear", "a lot"),
        ("route_inflate", math.inf),
        ("w_heading", -1.0),
    ],
)
def test_model_predictive_controller_names_a_bad_parameter(name, value):
    env = relative_env()
    with pytest.raises(ValueError, match=rf"^{name} = "):
        ModelPredictiveController.from_env(env, **{name: value})
    env.close()


@pytest.mark.parametrize("disturbance", [False, True], ids=["calm", "disturbed"])
def test_model_predictive_controller_avoids_a_single_obstacle_straight_ahead(disturbance):
    env = relative_env(disturbance=disturbance)
    ahead = Scenario("ahead", start=(0.0, 0.0, 0.0), goal=(12.0, 0.0), obstacles=((6.0, 0.0),))
    episode = fly(env, ModelPredictiveController.from_env(env), ahead)
    assert episode["first_reach"] is not None and not episode["collided"]
    assert episode["clearance"] > 0.1
    env.close()


HAND_MADE = {
    # two discs 0.2 m apart: the gap between them is too narrow, so round the outside
    "wall": Scenario("wall", (0.0, 0.0, 0.0), (11.0, 0.0), ((5.5, -1.7), (5.5, 1.7))),
    # the goal behind, past an obstacle: turn round first
    "behind": Scenario("behind", (0.0, 0.0, 0.0), (-9.0, 3.0), ((-4.5, 1.5),)),
    # one obstacle each side of the line: weave between them
    "slalom": Scenario("slalom", (0.0, 0.0, 0.0), (13.0, 0.0), ((4.0, 0.5), (9.0, -0.5))),
    "paper": paper_scenario(),
}


@pytest.mark.parametrize("disturbance", [False, True], ids=["calm", "disturbed"])
@pytest.mark.parametrize("name", HAND_MADE)
def test_model_predictive_controller_reaches_the_goal_of_hand_made_scenarios(name, disturbance):
    env = relative_env(disturbance=disturbance)
    episode = fly(env, ModelPredictiveController.from_env(env), HAND_MADE[name])
    assert episode["first_reach"] is not None and not episode["collided"], episode
    env.close()


def test_model_predictive_controller_flies_each_episode_like_a_fresh_one():
    """It remembers echoes within an episode: a new episode (its history zero-padded) starts it
    afresh, and asking twice about one observation changes nothing."""
    env = relative_env()
    used = ModelPredictiveController.from_env(env)
    fly(env, used, HAND_MADE["slalom"])
    after_another = fly(env, used, HAND_MADE["wall"])
    fresh = fly(env, ModelPredictiveController.from_env(env), HAND_MADE["wall"])
    assert after_another["actions"] == fresh["actions"]

    obs, _ = env.reset(options={"scenario": HAND_MADE["wall"]})
    controller = ModelPredictiveController.from_env(env)
    for action in fresh["actions"][:20]:
        assert controller.predict(obs) == controller.predict(obs) == action
        obs = env.step(action)[0]
    env.close()


def test_model_predictive_controller_refuses_a_delay_longer_than_an_interval():
    env = relative_env()
    with pytest.raises(ValueError, match=r"^actuation_delay = 0.75 s: .* up to one control"):
        ModelPredictiveController.from_env(env, actuation_delay=0.75)
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("delay", [0.25, 0.5])
def test_a_delay_aware_model_predictive_controller_holds_where_the_plain_one_collides(delay):
    """Certified layouts under an actuation delay, with the shipped policy's sonar (32 beams to
    5 m) and thrust range: measured on certified:60:424242, 0.98 (0.25 s) and 0.97 (0.5 s)
    success for the delay-aware controller, no collisions, against 0.50 and 0.23 for the one
    planning as if commands acted at once."""
    env = relative_env(
        actuation_delay=delay, sonar_range=5.0, n_beams=32, thrust_range=(-10.0, 15.0)
    )
    scenarios = parse_scenarios("certified:20:424242")
    rates = {}
    for known in (0.0, delay):
        controller = ModelPredictiveController.from_env(env, actuation_delay=known)
        runs = [run_episode(env, controller.predict, 0, scenario=s) for s in scenarios]
        rates[known] = (np.mean([r.success for r in runs]), np.mean([r.collided for r in runs]))
    assert rates[delay][0] >= 0.9 and rates[delay][1] <= 0.05, rates
    assert rates[delay][0] >= rates[0.0][0] + 0.3, rates
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("disturbance", [False, True], ids=["calm", "disturbed"])
def test_model_predictive_controller_beats_the_rule_on_random_scenarios(disturbance):
    """40 random scenarios (env seeds 0-39): measured 0.975 vs 0.35 calm and 0.95 vs 0.20
    disturbed with the tuned defaults."""
    env = relative_env(disturbance=disturbance)
    seeds = range(40)
    ours = success_rate(evaluate(env, ModelPredictiveController.from_env(env).predict, seeds))
    rule = success_rate(evaluate(env, RuleBasedController.from_env(env).predict, seeds))
    assert ours >= 0.8 and ours >= rule + 0.4, (ours, rule)
    env.close()
