"""Reward terms (eqs. 27-31, 35, 36) pinned against hand-computed values."""

from __future__ import annotations

import math

import pytest

from cdrloa.env.reward import PRESETS, make_reward


def test_presets_have_the_papers_weights():
    assert PRESETS["basic"] == {"distance": -1.5, "obstacles": -30.0}
    assert PRESETS["end_enhancement"] == {"distance": -1.5, "obstacles": -30.0, "end": 30.0}
    assert PRESETS["comprehensive"]["drift"] == -3.0


@pytest.mark.parametrize(
    "name, distance, collided, in_goal, u, v, expected",
    [
        # basic: -1.5 d - 30 [collided]
        ("basic", 5.0, False, False, 1.0, 0.2, -7.5),
        ("basic", 2.0, True, False, 1.0, 0.2, -1.5 * 2.0 - 30.0),
        # end enhancement inside the goal disc: + 30 / (|u| + |v|)
        ("end_enhancement", 1.0, False, True, 0.5, -0.25, -1.5 + 30.0 / 0.75),
        ("end_enhancement", 1.0, False, False, 0.5, -0.25, -1.5),
        # at rest on the goal the speed is floored at 0.1 m/s: 30 / 0.1 = 300
        ("end_enhancement", 0.0, False, True, 0.0, 0.0, 300.0),
        # comprehensive: drift term -3 when |u| < |v|
        ("comprehensive", 3.0, False, False, 0.1, -0.4, -4.5 - 3.0),
        ("comprehensive", 3.0, False, False, 0.4, -0.4, -4.5),
        ("comprehensive", 1.2, True, True, -0.2, 0.6, -1.8 - 30.0 + 30.0 / 0.8 - 3.0),
    ],
)
def test_reward_against_hand_computed_values(name, distance, collided, in_goal, u, v, expected):
    reward = make_reward(name)
    terms = reward.terms(distance, collided, in_goal, u, v)
    assert reward.total(terms) == pytest.approx(expected, rel=1e-12)


def test_terms_are_reported_unweighted():
    terms = make_reward("basic").terms(4.0, True, True, 0.1, 0.3)
    assert terms == {"distance": 4.0, "obstacles": 1.0, "end": pytest.approx(2.5), "drift": 1.0}


def test_weight_overrides_and_validation():
    reward = make_reward("basic", {"distance": -1.0, "drift": -10.0})
    assert reward.total(reward.terms(2.0, False, False, 0.0, 1.0)) == -12.0
    with pytest.raises(ValueError, match="'speed' is not a reward term"):
        make_reward("basic", {"speed": 1.0})
    with pytest.raises(ValueError, match="reward = 'fancy' is not one of"):
        make_reward("fancy")
    with pytest.raises(ValueError, match="reward weight end = nan must be finite"):
        make_reward("basic", {"end": math.nan})
    with pytest.raises(ValueError, match="end_speed_floor"):
        make_reward("basic", end_speed_floor=0.0)
    assert make_reward("end_enhancement", end_speed_floor=0.5).terms(0, 0, 1, 0, 0)["end"] == 2.0


def test_proximity_costs_every_step_close_to_an_obstacle():
    """Unlike the potential-based clearance term, proximity does not telescope: holding 0.75 m
    from a disc for three steps costs three times one step, at p = 1 - 0.75 / 1.5 = 0.5."""
    reward = make_reward("goal", {"proximity": -0.5})
    assert reward.term_names[-1] == "proximity"
    hold = reward.terms(2.0, False, False, 1.0, 0.0, clearance=0.75, previous=(2.0, 0.75))
    assert hold["proximity"] == 0.5 and hold["clearance"] == 0.0
    assert 3 * reward.weights["proximity"] * hold["proximity"] == -0.75
    clear = reward.terms(2.0, False, False, 1.0, 0.0, clearance=3.0, previous=(2.0, 3.0))
    assert clear["proximity"] == 0.0
    unweighted = make_reward("goal").terms(2.0, False, False, 1.0, 0.0, previous=(2.0, 2.0))
    assert "proximity" not in unweighted
