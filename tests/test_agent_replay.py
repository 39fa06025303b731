"""Replay buffer (n-step windows, truncation vs termination, wraparound, state); TD target."""

import numpy as np
import pytest
import torch

from cdrloa.agent import ReplayBuffer, td_target

OBS_SHAPE = (4, 9)


def obs_of(i: float) -> np.ndarray:
    """An observation that identifies transition i (for checking which next_obs was used)."""
    return np.full(OBS_SHAPE, i, dtype=np.float32)


def fill(buf: ReplayBuffer, episodes):
    """episodes: list of (length, end) with end in {"terminated", "truncated", None (ongoing)}.

    Transition t has reward t + 1, obs t and next_obs t + 0.5 (so the bootstrap source is visible).
    """
    t = 0
    for length, end in episodes:
        for j in range(length):
            last = j == length - 1
            buf.add(
                obs_of(t),
                t % 4,
                float(t + 1),
                obs_of(t + 0.5),
                terminated=last and end == "terminated",
                truncated=last and end == "truncated",
            )
            t += 1
    return t


# -- TD target -------------------------------------------------------------------------------


def test_td_target_plain_dqn_uses_max_of_target_net():
    rewards = torch.tensor([1.0, 0.5, -2.0])
    discounts = torch.tensor([0.9, 0.0, 0.81])
    next_q_target = torch.tensor([[1.0, 3.0], [2.0, 5.0], [-1.0, -4.0]])
    y = td_target(rewards, discounts, next_q_target)
    torch.testing.assert_close(y, torch.tensor([1.0 + 0.9 * 3.0, 0.5, -2.0 + 0.81 * -1.0]))


def test_td_target_double_dqn_selects_with_online_evaluates_with_target():
    rewards = torch.tensor([1.0, 0.5])
    discounts = torch.tensor([0.9, 0.9])
    next_q_target = torch.tensor([[1.0, 3.0], [2.0, 5.0]])
    next_q_online = torch.tensor([[4.0, 0.0], [0.0, 1.0]])  # argmax 0 and 1
    y = td_target(rewards, discounts, next_q_target, next_q_online)
    # a* = (0, 1) -> Q_target = (1, 5); plain DQN would have used (3, 5).
    torch.testing.assert_close(y, torch.tensor([1.0 + 0.9 * 1.0, 0.5 + 0.9 * 5.0]))


def test_td_target_n_step_from_replay_matches_hand_computation():
    buf = ReplayBuffer(10, OBS_SHAPE, n_step=3, gamma=0.9, seed=0)
    fill(buf, [(5, None)])  # rewards 1..5, ongoing episode
    s = buf.get([0])
    assert s.n_steps[0] == 3
    assert s.rewards[0] == pytest.approx(1 + 0.9 * 2 + 0.81 * 3)  # 5.23
    assert s.discounts[0] == pytest.approx(0.729)
    np.testing.assert_array_equal(s.next_obs[0], obs_of(2.5))
    next_q = torch.tensor([[2.0, 10.0, -1.0, 0.0]])
    y = td_target(torch.from_numpy(s.rewards), torch.from_numpy(s.discounts), next_q)
    assert y.item() == pytest.approx(5.23 + 0.729 * 10.0)


# -- truncation vs termination ---------------------------------------------------------------


def test_one_step_bootstraps_through_truncation_not_termination():
    buf = ReplayBuffer(10, OBS_SHAPE, n_step=1, gamma=0.99, seed=0)
    fill(buf, [(2, "truncated"), (2, "terminated"), (1, None)])
    s = buf.get(np.arange(5))
    np.testing.assert_allclose(s.discounts, [0.99, 0.99, 0.99, 0.0, 0.99])
    np.testing.assert_array_equal(s.rewards, [1, 2, 3, 4, 5])
    # The truncated step bootstraps from its own (real final) next_obs, not the next reset obs.
    np.testing.assert_array_equal(s.next_obs[1], obs_of(1.5))


@pytest.mark.parametrize("end", ["terminated", "truncated"])
def test_n_step_window_stops_at_episode_end(end):
    g = 0.5
    buf = ReplayBuffer(20, OBS_SHAPE, n_step=3, gamma=g, seed=0)
    # Episode A: transitions 0..3 (rewards 1..4), ends at 3; episode B: 4..6, ongoing.
    fill(buf, [(4, end), (3, None)])
    s = buf.get(np.arange(7))
    boot = 0.0 if end == "terminated" else 1.0
    expected = {
        # start: (k, reward sum, discount, next_obs id)
        0: (3, 1 + g * 2 + g**2 * 3, g**3, 2.5),
        1: (3, 2 + g * 3 + g**2 * 4, g**3 * boot, 3.5),  # window ends exactly at the end
        2: (2, 3 + g * 4, g**2 * boot, 3.5),  # stops at the end, does not enter episode B
        3: (1, 4, g * boot, 3.5),
        4: (3, 5 + g * 6 + g**2 * 7, g**3, 6.5),
        5: (2, 6 + g * 7, g**2, 6.5),  # stops at the newest transition
        6: (1, 7, g, 6.5),
    }
    for i, (k, ret, disc, nxt) in expected.items():
        assert s.n_steps[i] == k, i
        assert s.rewards[i] == pytest.approx(ret), i
        assert s.discounts[i] == pytest.approx(disc), i
        np.testing.assert_array_equal(s.next_obs[i], obs_of(nxt))
        np.testing.assert_array_equal(s.obs[i], obs_of(i))


def test_n_step_window_does_not_cross_ring_write_position():
    buf = ReplayBuffer(5, OBS_SHAPE, n_step=3, gamma=0.5, seed=0)
    fill(buf, [(7, None)])  # transitions 0..6; slots hold 5, 6, 2, 3, 4
    assert len(buf) == 5 and buf.pos == 2
    s = buf.get(np.arange(5))
    np.testing.assert_array_equal(s.obs[:, 0, 0], [5, 6, 2, 3, 4])
    # Slot 4 (transition 4) wraps to slots 0, 1 (transitions 5, 6): a valid continuation.
    assert s.n_steps[4] == 3 and s.rewards[4] == pytest.approx(5 + 0.5 * 6 + 0.25 * 7)
    # Slot 1 holds the newest transition; slot 2 after it is the oldest data: must stop.
    assert s.n_steps[1] == 1 and s.rewards[1] == pytest.approx(7)
    np.testing.assert_array_equal(s.next_obs[1], obs_of(6.5))
    assert s.n_steps[0] == 2 and s.rewards[0] == pytest.approx(6 + 0.5 * 7)


# -- sampling --------------------------------------------------------------------------------


def test_sample_shapes_dtypes_and_valid_indices_before_full():
    buf = ReplayBuffer(100, OBS_SHAPE, n_step=3, gamma=0.99, seed=1)
    fill(buf, [(10, "truncated")])
    s = buf.sample(256)
    assert s.obs.shape == s.next_obs.shape == (256, *OBS_SHAPE)
    assert s.obs.dtype == s.next_obs.dtype == np.float32
    assert s.actions.shape == s.rewards.shape == s.discounts.shape == (256,)
    assert s.actions.dtype == np.int64 and s.rewards.dtype == s.discounts.dtype == np.float32
    assert s.indices.min() >= 0 and s.indices.max() < 10
    assert len(np.unique(s.indices)) > 5  # actually random, not a constant index
    np.testing.assert_array_equal(s.obs[:, 0, 0], s.indices)  # obs belongs to its slot


def test_sample_after_wraparound_covers_all_slots_and_only_recent_data():
    buf = ReplayBuffer(8, OBS_SHAPE, n_step=1, seed=2)
    fill(buf, [(20, None)])
    s = buf.sample(500)
    assert set(s.indices.tolist()) == set(range(8))
    assert set(s.obs[:, 0, 0].astype(int).tolist()) == set(range(12, 20))


def test_sample_from_empty_buffer_raises():
    with pytest.raises(ValueError, match="empty"):
        ReplayBuffer(4, OBS_SHAPE).sample(2)
    buf = ReplayBuffer(4, OBS_SHAPE)
    fill(buf, [(2, None)])
    with pytest.raises(IndexError):
        buf.get([2])


# -- state -----------------------------------------------------------------------------------


def test_state_dict_round_trip_continues_identically():
    a = ReplayBuffer(16, OBS_SHAPE, n_step=3, gamma=0.9, seed=3)
    fill(a, [(5, "terminated"), (6, None)])
    a.sample(7)  # advance the RNG
    b = ReplayBuffer(16, OBS_SHAPE, n_step=3, gamma=0.9, seed=99)
    b.load_state_dict(a.state_dict())
    assert (b.pos, b.size) == (a.pos, a.size)
    for _ in range(3):
        sa, sb = a.sample(32), b.sample(32)
        for x, y in zip(sa, sb, strict=True):
            np.testing.assert_array_equal(x, y)
    # Keep writing past the wrap point: still identical.
    for buf in (a, b):
        fill(buf, [(9, "truncated")])
    for x, y in zip(a.sample(64), b.sample(64), strict=True):
        np.testing.assert_array_equal(x, y)


def test_load_state_dict_rejects_mismatched_buffer():
    a = ReplayBuffer(16, OBS_SHAPE, n_step=3)
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(8, OBS_SHAPE, n_step=3).load_state_dict(a.state_dict())
    with pytest.raises(ValueError, match="n_step"):
        ReplayBuffer(16, OBS_SHAPE, n_step=1).load_state_dict(a.state_dict())
