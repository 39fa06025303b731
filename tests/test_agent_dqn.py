"""DQN: learn loop, seeding, determinism, checkpoint/resume equivalence, save/load, learning."""

import copy
import math
import random

import gymnasium as gym
import numpy as np
import pytest
import torch

import cdrloa.agent.runtime as runtime
from cdrloa.agent import DQN, DQNConfig, EpisodeStats, configure_torch_threads
from cdrloa.env.mirror import ObservationMirror


@pytest.fixture(autouse=True, scope="module")
def torch_process_settings():
    """One thread (fastest for these tiny nets); process-wide torch settings that DQN touches
    are restored afterwards so other test modules are unaffected."""
    threads = torch.get_num_threads()
    deterministic = torch.are_deterministic_algorithms_enabled()
    warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    assert configure_torch_threads(1) == 1 and torch.get_num_threads() == 1
    yield
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(deterministic, warn_only=warn_only)


class ChainEnv(gym.Env):
    """Walk to the goal on a 1-D chain, observed like the vessel env: 4 stacked frames of 9.

    Position p sits in the ``x`` slot (index 4), the last action in ``tau_u_prev`` (index 7).
    Actions move p by (+1, -1, 0, -1), so a random walk drifts away from the goal. Reward
    -(goal - p) / goal per step; reaching the goal terminates, 50 steps truncate. The start
    (0 or 1) is drawn from ``np_random``, so reset seeds matter.
    """

    MOVES = (1, -1, 0, -1)

    def __init__(self, goal: int = 8, max_steps: int = 50):
        self.goal, self.max_steps = goal, max_steps
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (4, 9), np.float32)
        self.action_space = gym.spaces.Discrete(4)
        self.observation_scale = np.array([1, 1, 1, 1, goal, 1, 1, 4, 1], np.float32)
        self.reset_seeds = []

    def _push(self, action: int):
        self.stack = np.roll(self.stack, 1, axis=0)
        self.stack[0] = 0
        self.stack[0, 4], self.stack[0, 7] = self.p, action

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.reset_seeds.append(seed)
        self.p, self.t = int(self.np_random.integers(0, 2)), 0
        self.stack = np.zeros((4, 9), np.float32)
        self._push(0)
        return self.stack.copy(), {}

    def step(self, action):
        self.p = min(max(self.p + self.MOVES[action], 0), self.goal)
        self.t += 1
        self._push(action)
        terminated = self.p == self.goal
        truncated = self.t >= self.max_steps and not terminated
        reward = -(self.goal - self.p) / self.goal
        return self.stack.copy(), reward, terminated, truncated, {"p": self.p, "t": self.t}


def small_config(**kw) -> DQNConfig:
    base = dict(
        learning_starts=40,
        batch_size=16,
        buffer_size=1000,
        eps_decay=300,
        conv_channels=(8, 16),
        hidden=32,
        target_update_interval=20,
        seed=7,
    )
    return DQNConfig(**{**base, **kw})


def run(agent: DQN, env: gym.Env, episodes: int, also=None) -> list[EpisodeStats]:
    """learn() recording every EpisodeStats; ``also`` is an extra per-episode callback."""
    stats: list[EpisodeStats] = []

    def callback(s):
        stats.append(s)
        if also is not None:
            also(s)

    agent.learn(env, episodes, callback=callback)
    return stats


def assert_same_training_state(a: DQN, b: DQN):
    assert (a.average_net is None) == (b.average_net is None)
    for net in ("q_net", "target_net", "average_net"):
        if getattr(a, net) is None:
            continue
        sa, sb = getattr(a, net).state_dict(), getattr(b, net).state_dict()
        assert sa.keys() == sb.keys()
        for k in sa:
            assert torch.equal(sa[k], sb[k]), (net, k)
    oa, ob = a.optimizer.state_dict(), b.optimizer.state_dict()
    assert oa.keys() == ob.keys()
    for k in oa:
        same = torch.equal(oa[k], ob[k]) if isinstance(oa[k], torch.Tensor) else oa[k] == ob[k]
        assert same, ("optimizer", k)
    ra, rb = a.replay.state_dict(), b.replay.state_dict()
    for k in ra:
        np.testing.assert_array_equal(ra[k], rb[k], err_msg=k)  # also compares the RNG dicts
    counters = ("num_timesteps", "num_episodes", "num_updates")
    assert [getattr(a, c) for c in counters] == [getattr(b, c) for c in counters]
    assert a.rng.bit_generator.state == b.rng.bit_generator.state


def returns(stats):
    return [s.episode_return for s in stats]


# -- learn loop ------------------------------------------------------------------------------


def test_episode_stats_callback_and_stop():
    env = ChainEnv()
    agent = DQN.from_env(env, small_config(learning_starts=60))
    seen = []

    def cb(s: EpisodeStats):
        seen.append(s)
        return s.episode < 2  # False after the third episode -> stop

    agent.learn(env, 10, callback=cb)
    assert [s.episode for s in seen] == [0, 1, 2]
    assert agent.num_episodes == 3
    assert sum(s.length for s in seen) == agent.num_timesteps
    last = seen[-1]
    assert last.info["t"] == last.length and last.total_timesteps == agent.num_timesteps
    assert last.truncated != last.terminated
    assert -last.length <= last.episode_return <= 0
    assert math.isnan(seen[0].mean_loss)  # 50 steps < learning_starts: no update yet
    assert seen[-1].mean_loss > 0 and 0.05 <= seen[-1].epsilon < 1


def test_reset_seeds_follow_episode_index_and_resume():
    env = ChainEnv()
    agent = DQN.from_env(env, small_config(seed=100, learning_starts=10_000))
    agent.learn(env, 3)
    agent.learn(env, 2)  # continues from the agent's own episode counter
    agent.learn(env, 1, start_episode=10)
    assert env.reset_seeds == [100, 101, 102, 103, 104, 110]


def test_truncated_final_transition_is_stored_as_truncation():
    env = ChainEnv(goal=10_000)  # unreachable: every episode ends by the time limit
    agent = DQN.from_env(env, small_config(learning_starts=10_000))
    agent.learn(env, 2)
    r = agent.replay
    assert r.size == 100 and not r.terminated[:100].any()
    np.testing.assert_array_equal(np.flatnonzero(r.truncated[:100]), [49, 99])


def test_reward_scale_applies_to_stored_rewards_not_reported_returns():
    env = ChainEnv(goal=10_000)
    agent = DQN.from_env(env, small_config(learning_starts=10_000, reward_scale=0.5))
    (stats,) = run(agent, env, 1)
    stored = agent.replay.rewards[: stats.length]
    assert stored.sum() == pytest.approx(0.5 * stats.episode_return)
    assert -50 < stats.episode_return < -49  # unscaled: ~-1 per step


def test_hard_and_polyak_target_updates():
    env = ChainEnv(goal=10_000)

    def trained(**kw):
        agent = DQN.from_env(env, small_config(learning_starts=1, **kw))
        agent.learn(env, 1)  # 50 updates
        assert agent.num_updates == 50
        return [
            torch.equal(p, t)
            for p, t in zip(agent.q_net.parameters(), agent.target_net.parameters(), strict=True)
        ]

    assert all(trained(target_update_interval=25))  # copied at the 50th (= last) update
    assert not any(trained(target_update_interval=7))  # last copy at update 49
    assert all(trained(target_update="polyak", tau=1.0))
    assert not any(trained(target_update="polyak", tau=0.01))


def test_epsilon_schedule_linear_in_steps_or_episodes():
    space = ChainEnv()
    agent = DQN.from_env(space, DQNConfig(eps_start=1.0, eps_end=0.1, eps_decay=100))
    agent.num_timesteps = 50
    assert agent.epsilon() == pytest.approx(0.55)
    agent.num_timesteps = 1000
    assert agent.epsilon() == pytest.approx(0.1)
    agent = DQN.from_env(space, DQNConfig(eps_decay=10, eps_decay_unit="episodes", eps_end=0.0))
    agent.num_timesteps, agent.num_episodes = 10_000, 5
    assert agent.epsilon() == pytest.approx(0.5)


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="lr"):
        DQNConfig(lr=0)
    with pytest.raises(ValueError, match="target_update"):
        DQNConfig(target_update="soft")
    for bad in ({"lr": math.inf}, {"eps_decay": math.inf}, {"max_grad_norm": "inf"}):
        with pytest.raises(ValueError, match=f"DQNConfig.{next(iter(bad))} has invalid value"):
            DQNConfig(**bad)
    with pytest.raises(ValueError, match="bogus"):
        DQNConfig.from_dict({**DQNConfig().to_dict(), "bogus": 1})
    with pytest.raises(TypeError, match="Discrete"):
        DQN(ChainEnv().observation_space, gym.spaces.Box(-1, 1, (2,)))
    agent = DQN(gym.spaces.Box(-1, 1, (4, 8), np.float32), gym.spaces.Discrete(4))
    with pytest.raises(ValueError, match="observation_space shape"):
        agent.learn(ChainEnv(), 1)


# -- determinism and resume ------------------------------------------------------------------


def test_same_seed_identical_different_seed_differs():
    env = ChainEnv()
    a, b, c = (DQN.from_env(env, small_config(seed=s)) for s in (3, 3, 4))
    ra, rb, rc = run(a, env, 4), run(b, env, 4), run(c, env, 4)
    assert returns(ra) == returns(rb)
    assert [s.mean_loss for s in ra[1:]] == [s.mean_loss for s in rb[1:]]
    assert_same_training_state(a, b)
    assert returns(ra) != returns(rc)
    assert not torch.equal(a.q_net.trunk[0].weight, c.q_net.trunk[0].weight)


# A made-up reflection of ChainEnv's frames and actions: not a symmetry of its dynamics, but
# an involution of the right sizes, which is all that resuming and refusing need.
CHAIN_MIRROR = ObservationMirror(
    (0, 1, 2, 3, 4, 5, 6, 7, 8), (1, -1, 1, 1, 1, 1, 1, 1, -1), (1, 0, 3, 2)
)


@pytest.mark.parametrize(
    "target_update, prioritized, lr_end, average, mirror",
    [
        ("hard", False, None, None, False),
        ("polyak", False, None, None, False),
        ("polyak", True, None, None, False),
        ("polyak", False, 1e-5, None, False),
        ("hard", False, None, 0.02, False),
        ("polyak", True, None, None, True),
    ],
)
def test_checkpoint_resume_equals_straight_run(
    tmp_path, target_update, prioritized, lr_end, average, mirror
):
    env = ChainEnv()
    if mirror:
        env.observation_mirror = CHAIN_MIRROR
    cfg = small_config(
        target_update=target_update,
        tau=0.05,
        prioritized_replay=prioritized,
        lr_end=lr_end,
        lr_decay_steps=200,
        policy_average=average,
        mirror_augment=mirror,
    )
    n = 6

    # Straight run; a callback checkpoints after episode n/2 the way a trainer would.
    straight = DQN.from_env(env, cfg)
    mid_ckpt = tmp_path / "run" / "mid.pt"

    def cb(s):
        if s.episode == n // 2 - 1:
            straight.save_checkpoint(mid_ckpt)

    straight_returns = returns(run(straight, env, n, also=cb))

    # n/2 episodes, checkpoint, load into a fresh process state, n/2 more.
    first = DQN.from_env(env, cfg)
    first_half = returns(run(first, env, n // 2))
    torch_rng, py_rng = torch.get_rng_state(), random.getstate()
    ckpt = first.save_checkpoint(tmp_path / "half.pt")
    torch.manual_seed(12345)  # clobber the global RNGs: the checkpoint restores them
    random.seed(54321)
    resumed = DQN.load_checkpoint(ckpt)
    assert torch.equal(torch.get_rng_state(), torch_rng) and random.getstate() == py_rng
    second_half = returns(run(resumed, env, n // 2))
    assert first_half + second_half == straight_returns
    assert_same_training_state(resumed, straight)

    # The checkpoint taken inside the straight run's callback resumes the same way.
    resumed_cb = DQN.load_checkpoint(mid_ckpt)
    assert returns(run(resumed_cb, env, n // 2)) == straight_returns[n // 2 :]
    assert_same_training_state(resumed_cb, straight)
    assert straight.num_updates > 100  # the comparison covered real training


def test_learning_rate_falls_linearly_to_lr_end_and_stays():
    env = ChainEnv()
    constant = DQN.from_env(env, small_config(lr=1e-3))
    decaying = DQN.from_env(env, small_config(lr=1e-3, lr_end=1e-4, lr_decay_steps=400))
    for steps, expected in [(0, 1e-3), (100, 7.75e-4), (200, 5.5e-4), (400, 1e-4), (900, 1e-4)]:
        constant.num_timesteps = decaying.num_timesteps = steps
        assert constant.learning_rate == 1e-3
        assert decaying.learning_rate == pytest.approx(expected, rel=1e-12)
    # the step size Adam uses is the schedule's at the update's env step
    decaying.num_timesteps = 0
    run(decaying, env, 2)
    assert decaying.num_updates > 0
    assert decaying.optimizer.lr == pytest.approx(
        1e-3 + (decaying.num_timesteps / 400) * (1e-4 - 1e-3), rel=1e-12
    )


def test_the_averaged_policy_is_the_moving_average_of_the_online_weights(tmp_path):
    """With ``policy_average = a`` the policy (``predict``, ``save``) is theta_bar <- (1 - a)
    theta_bar + a theta after every update, while exploration acts with the online network;
    the saved policy and its reload act as the average, and a checkpoint keeps both."""
    env = ChainEnv()
    a = 0.05
    agent = DQN.from_env(env, small_config(policy_average=a))
    flat = lambda net: torch.cat([p.detach().flatten() for p in net.parameters()])  # noqa: E731
    expected = flat(agent.q_net).clone()
    original_step = agent._train_step

    def step():  # the closed form, one update at a time
        loss = original_step()
        expected.mul_(1 - a).add_(a * flat(agent.q_net))
        return loss

    agent._train_step = step
    run(agent, env, 4)
    assert agent.num_updates > 50
    torch.testing.assert_close(flat(agent.average_net), expected, rtol=1e-5, atol=1e-6)
    assert not torch.equal(flat(agent.average_net), flat(agent.q_net))
    obs = np.stack([env.reset(seed=i)[0] for i in range(8)]).astype(np.float32)
    obs += np.random.default_rng(0).normal(size=obs.shape).astype(np.float32)
    with torch.inference_mode():
        average_q = agent.average_net(torch.from_numpy(obs))
        online_q = agent.q_net(torch.from_numpy(obs))
    np.testing.assert_array_equal(agent.predict(obs), average_q.argmax(1).numpy())
    assert agent._greedy(obs[0]) == int(online_q[0].argmax())
    loaded = DQN.load(agent.save(tmp_path / "policy.pt"))
    with torch.inference_mode():
        torch.testing.assert_close(loaded.policy_net(torch.from_numpy(obs)), average_q)
    resumed = DQN.load_checkpoint(agent.save_checkpoint(tmp_path / "ckpt.pt"))
    assert_same_training_state(resumed, agent)
    with pytest.raises(ValueError, match="DQNConfig.policy_average "):
        small_config(policy_average=0.0)


def test_mirror_augment_trains_on_each_transition_or_its_mirror_image_half_and_half(tmp_path):
    env = ChainEnv()
    env.observation_mirror = CHAIN_MIRROR
    agent = DQN.from_env(env, small_config(mirror_augment=True, batch_size=400))
    run(agent, env, 3)
    plain = DQN.from_env(env, small_config(batch_size=400))
    run(plain, env, 3)
    assert agent.num_updates == plain.num_updates > 0
    assert not torch.equal(agent._online.flat, plain._online.flat)  # the updates used it
    batch = agent.replay.get(np.arange(400) % len(agent.replay))
    augmented = agent._mirror_half(batch)
    flipped = augmented.actions != batch.actions  # the map moves every action
    assert 150 < flipped.sum() < 250
    for field in ("obs", "next_obs"):
        original, seen = getattr(batch, field), getattr(augmented, field)
        np.testing.assert_array_equal(seen[flipped], CHAIN_MIRROR.observations(original[flipped]))
        np.testing.assert_array_equal(seen[~flipped], original[~flipped])
    np.testing.assert_array_equal(
        augmented.actions[flipped], CHAIN_MIRROR.actions(batch.actions[flipped])
    )
    for field in ("rewards", "discounts", "indices", "n_steps"):
        np.testing.assert_array_equal(getattr(augmented, field), getattr(batch, field))
    assert not np.shares_memory(augmented.obs, agent.replay.obs)  # the replay is left as it was
    # the saved policy and the checkpoint carry the map, so both load with it
    assert DQN.load(agent.save(tmp_path / "policy.pt")).mirror == CHAIN_MIRROR
    assert DQN.load_checkpoint(agent.save_checkpoint(tmp_path / "ckpt.pt")).mirror == CHAIN_MIRROR


def test_mirror_augment_without_a_mirror_map_or_with_one_of_another_size_is_refused():
    env = ChainEnv()
    with pytest.raises(ValueError, match=r"mirror_augment = True needs the observation's mirror"):
        DQN.from_env(env, small_config(mirror_augment=True))
    narrow = ObservationMirror((1, 0), (1, 1), (1, 0, 3, 2))
    with pytest.raises(ValueError, match=r"mirror maps 2 features and 4 actions; the obse.* 9 per"):
        DQN.from_env(env, small_config(), mirror=narrow)
    with pytest.raises(ValueError, match=r"DQNConfig.mirror_augment has invalid value 1"):
        small_config(mirror_augment=1)


def test_a_mirror_symmetric_agent_trains_saves_and_loads_a_symmetric_network(tmp_path):
    env = ChainEnv()
    env.observation_mirror = CHAIN_MIRROR
    agent = DQN.from_env(env, small_config(mirror_symmetric=True))
    run(agent, env, 3)
    assert agent.num_updates > 0 and agent.q_net.symmetric and agent.target_net.symmetric
    obs = np.random.default_rng(0).normal(size=(16, 4, 9)).astype(np.float32)
    q = torch_q(agent.q_net, obs)
    mirrored = torch_q(agent.q_net, CHAIN_MIRROR.observations(obs))
    np.testing.assert_array_equal(mirrored, q[:, list(CHAIN_MIRROR.action_order)])
    for loaded in (
        DQN.load(agent.save(tmp_path / "policy.pt")),
        DQN.load_checkpoint(agent.save_checkpoint(tmp_path / "ckpt.pt")),
    ):
        assert loaded.q_net.symmetric and loaded.config.mirror_symmetric
        np.testing.assert_array_equal(torch_q(loaded.q_net, obs), q)
    with pytest.raises(ValueError, match=r"mirror_symmetric = True needs the observation's mirr"):
        DQN.from_env(ChainEnv(), small_config(mirror_symmetric=True))
    with pytest.raises(ValueError, match=r"DQNConfig.mirror_symmetric has invalid value 1"):
        small_config(mirror_symmetric=1)


def torch_q(net, obs: np.ndarray) -> np.ndarray:
    with torch.inference_mode():
        return net(torch.as_tensor(obs)).numpy()


@pytest.mark.parametrize(
    "bad", [dict(lr_end=0.0), dict(lr_end=-1e-4), dict(lr_end=math.inf), dict(lr_decay_steps=0)]
)
def test_bad_lr_schedule_is_refused_by_name(bad):
    with pytest.raises(ValueError, match=f"DQNConfig.{next(iter(bad))} "):
        small_config(**bad)


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    env = ChainEnv()
    agent = DQN.from_env(env, small_config())
    path = tmp_path / "ckpt.pt"
    agent.save_checkpoint(path)
    good = path.read_bytes()

    def broken_save(obj, f):
        f.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(runtime.torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        agent.save_checkpoint(path)
    assert path.read_bytes() == good
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt.pt"]  # no temp file left behind


# -- predict / save / load -------------------------------------------------------------------


def test_predict_shapes_and_consistency():
    env = ChainEnv()
    agent = DQN.from_env(env, small_config())
    obs = np.random.default_rng(0).normal(size=(5, 4, 9)).astype(np.float32)
    single = agent.predict(obs[0])
    assert isinstance(single, int) and 0 <= single < 4
    batch = agent.predict(obs)
    assert isinstance(batch, np.ndarray) and batch.shape == (5,) and batch.dtype == np.int64
    assert batch[0] == single
    with torch.no_grad():
        np.testing.assert_array_equal(batch, agent.q_net(torch.from_numpy(obs)).argmax(1).numpy())
    stochastic = agent.predict(obs, deterministic=False)
    assert stochastic.shape == (5,) and ((stochastic >= 0) & (stochastic < 4)).all()
    with pytest.raises(ValueError, match="shape"):
        agent.predict(np.zeros((4, 8)))


def test_predict_respects_discrete_start():
    agent = DQN(gym.spaces.Box(-1, 1, (3,), np.float32), gym.spaces.Discrete(2, start=5))
    assert agent.predict(np.zeros(3)) in (5, 6)


def test_save_load_policy_round_trip(tmp_path):
    env = ChainEnv()
    agent = DQN.from_env(env, small_config())
    run(agent, env, 2)
    path = agent.save(tmp_path / "policy.pt")
    loaded = DQN.load(path)
    assert loaded.config == agent.config
    expected_scale = np.broadcast_to(env.observation_scale, (4, 9))
    np.testing.assert_array_equal(loaded.q_net.obs_scale.numpy(), expected_scale)
    obs = np.random.default_rng(1).normal(size=(64, 4, 9)).astype(np.float32) * 4
    np.testing.assert_array_equal(loaded.predict(obs), agent.predict(obs))
    # A checkpoint also carries the policy.
    ckpt = agent.save_checkpoint(tmp_path / "ckpt.pt")
    np.testing.assert_array_equal(DQN.load(ckpt).predict(obs), agent.predict(obs))
    with pytest.raises(ValueError, match="checkpoint"):
        DQN.load_checkpoint(path)  # a policy file is not a training checkpoint
    torch.save({"weights": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="expected"):
        DQN.load(tmp_path / "other.pt")


@pytest.mark.parametrize("max_grad_norm", [None, 10.0])
def test_non_finite_gradients_stop_training_with_or_without_clipping(max_grad_norm):
    env = ChainEnv()
    agent = DQN.from_env(env, small_config(learning_starts=10, max_grad_norm=max_grad_norm))
    with torch.no_grad():
        agent.q_net.trunk[0].weight[0, 0] = math.nan
    with pytest.raises(FloatingPointError, match="gradient norm of the QNetwork is nan"):
        run(agent, env, 1)


def test_a_deep_copied_agent_refuses_to_train_instead_of_training_nothing():
    env = ChainEnv()
    agent = DQN.from_env(env, small_config(learning_starts=10))
    run(agent, env, 1)
    clone = copy.deepcopy(agent)
    with pytest.raises(RuntimeError, match="no longer share storage"):
        run(clone, env, 1)
    run(agent, env, 1)  # the original is unaffected


# -- learning --------------------------------------------------------------------------------


def greedy_return(agent: DQN, env: gym.Env, seeds) -> float:
    total = 0.0
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        done = False
        while not done:
            obs, r, terminated, truncated, _ = env.step(agent.predict(obs))
            total += r
            done = terminated or truncated
    return total / len(seeds)


@pytest.mark.parametrize("seed, prioritized", [(0, False), (3, False), (0, True)])
def test_learns_chain_much_better_than_random(seed, prioritized):
    env = ChainEnv()
    rng = np.random.default_rng(0)
    random_total = 0.0
    for seed in range(10):
        env.reset(seed=seed)
        done = False
        while not done:
            _, r, terminated, truncated, _ = env.step(int(rng.integers(4)))
            random_total += r
            done = terminated or truncated
    random_return = random_total / 10
    assert random_return < -30  # random play stays far from the goal for ~all 50 steps

    # Default hyperparameters, except a budget-sized exploration phase.
    config = DQNConfig(
        learning_starts=200, eps_decay=1000, seed=seed, prioritized_replay=prioritized
    )
    agent = DQN.from_env(env, config)
    agent.learn(env, 60)  # ~1000 env steps
    learned = greedy_return(agent, env, seeds=range(1000, 1006))
    assert learned > -8, learned  # optimum ~ -3 (walk straight there: 8 steps)
