"""Prioritised replay: the sum tree finds the leaf a cumulative mass falls in, windows are drawn
in proportion to their priorities with the weights that undo it, and the state round-trips."""

from __future__ import annotations

import numpy as np
import pytest

from cdrloa.agent.prioritized import PRIORITY_EPSILON, PrioritizedReplayBuffer, SumTree


def test_sum_tree_finds_the_leaf_of_each_mass_as_a_cumulative_search_does():
    rng = np.random.default_rng(0)
    tree = SumTree(37)  # not a power of two: 64 leaves, 27 of them never set
    weights = rng.random(37) * (rng.random(37) > 0.3)  # some zero: never found
    tree.set(np.arange(37), weights)
    tree.set(np.array([5, 5]), np.array([9.0, 2.5]))  # a repeated index keeps its last value
    weights[5] = 2.5
    assert tree.total == pytest.approx(weights.sum())
    mass = rng.random(10_000) * tree.total
    want = np.searchsorted(np.cumsum(weights), mass, side="right")
    np.testing.assert_array_equal(tree.find(mass), want)
    assert (weights[tree.find(mass)] > 0).all()
    rebuilt = SumTree(37)
    rebuilt.nodes[rebuilt.leaves : rebuilt.leaves + 37] = weights
    rebuilt.rebuild()
    np.testing.assert_array_equal(rebuilt.nodes, tree.nodes)


def _filled(n: int, alpha: float = 1.0, seed: int = 0) -> PrioritizedReplayBuffer:
    buffer = PrioritizedReplayBuffer(64, (2,), alpha=alpha, n_step=1, seed=seed)
    for i in range(n):
        buffer.add(np.full(2, i), i % 4, float(i), np.full(2, i + 1), False, False)
    return buffer


def test_windows_are_drawn_in_proportion_to_priority_with_weights_that_undo_it():
    buffer = _filled(4)
    np.testing.assert_array_equal(buffer.tree.get(np.arange(4)), 1.0)  # new: the largest so far
    errors = np.array([0.0, 1.0, 2.0, 5.0])
    buffer.update_priorities(np.arange(4), errors)
    priorities = errors + PRIORITY_EPSILON  # alpha = 1
    counts = np.zeros(4)
    for _ in range(500):
        sample, weights = buffer.sample_weighted(32, beta=1.0)
        counts += np.bincount(sample.indices, minlength=4)
        # beta = 1: weight ~ 1 / P, over the batch's largest
        expected = (1 / priorities[sample.indices]) / (1 / priorities[sample.indices]).max()
        np.testing.assert_allclose(weights, expected, rtol=1e-6)
    np.testing.assert_allclose(counts / counts.sum(), priorities / priorities.sum(), atol=0.01)
    assert counts[0] < 10  # a zero error is drawable, but hardly ever
    _, flat = buffer.sample_weighted(32, beta=0.0)
    np.testing.assert_array_equal(flat, 1.0)
    buffer.add(np.zeros(2), 0, 0.0, np.zeros(2), False, False)
    assert buffer.tree.get(np.array([4]))[0] == pytest.approx(5.0 + PRIORITY_EPSILON)


def test_alpha_flattens_the_priorities_and_bad_errors_are_refused():
    buffer = _filled(2, alpha=0.5)
    buffer.update_priorities(np.array([0, 1]), np.array([-3.0, 8.0]))  # |error|
    np.testing.assert_allclose(
        buffer.tree.get(np.array([0, 1])), np.sqrt(np.array([3.0, 8.0]) + PRIORITY_EPSILON)
    )
    with pytest.raises(ValueError, match="not finite"):
        buffer.update_priorities(np.array([0]), np.array([np.nan]))
    with pytest.raises(ValueError, match="alpha"):
        PrioritizedReplayBuffer(8, (2,), alpha=-1.0)


def test_state_round_trip_continues_identically_and_refuses_a_uniform_state():
    a = _filled(40, alpha=0.6, seed=3)
    a.update_priorities(np.arange(0, 40, 3), np.linspace(0, 4, 14))
    b = PrioritizedReplayBuffer(64, (2,), alpha=0.6, n_step=1, seed=99)
    b.load_state_dict(a.state_dict())
    for _ in range(3):
        (sa, wa), (sb, wb) = a.sample_weighted(16, 0.5), b.sample_weighted(16, 0.5)
        np.testing.assert_array_equal(sa.indices, sb.indices)
        np.testing.assert_array_equal(wa, wb)
        a.update_priorities(sa.indices, wa)
        b.update_priorities(sb.indices, wb)
    np.testing.assert_array_equal(a.tree.nodes, b.tree.nodes)
    with pytest.raises(ValueError, match="alpha"):
        PrioritizedReplayBuffer(64, (2,), alpha=0.5, n_step=1).load_state_dict(a.state_dict())
    from cdrloa.agent.replay import ReplayBuffer

    uniform = ReplayBuffer(64, (2,), n_step=1)
    with pytest.raises(ValueError, match="no priorities"):
        b.load_state_dict(uniform.state_dict())
