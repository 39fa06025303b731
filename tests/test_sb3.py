"""Stable-Baselines3 as an external client of the environment's public API, unchanged: SB3's env
checker accepts it, and a short SB3 DQN run sees our episode structure (T_c = 50 steps ending in
a time-limit truncation, which SB3 must bootstrap, not treat as terminal) and our observations.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import DQN
from stable_baselines3.common.env_checker import check_env

import cdrloa

pytestmark = pytest.mark.usefixtures("library_fmu")  # the session's FMU, not build/Vessel.fmu

EPISODES = 4


@pytest.mark.filterwarnings("ignore:Your observation.*unconventional shape")
def test_sb3_checks_and_trains_on_our_env_and_sees_its_episode_structure():
    torch.set_num_threads(1)  # small nets on 2 cores: more threads only contend
    env = gym.make(cdrloa.ENV_ID, scenario="random", obs_mode="relative")
    check_env(env.unwrapped, warn=True)
    steps = env.unwrapped.max_steps  # T_c
    model = DQN(
        "MlpPolicy",
        env,
        learning_starts=steps,
        buffer_size=1_000,
        batch_size=32,
        train_freq=4,
        target_update_interval=50,
        seed=0,
        verbose=0,
        policy_kwargs={"net_arch": [32]},
    )
    model.learn(total_timesteps=EPISODES * steps)
    assert model._n_updates > 0  # SB3 really trained on it

    # every episode SB3 ran is T_c steps long and ends in a truncation SB3 recognised as a time
    # limit (stored as a timeout: bootstrapped), never in a termination
    assert [info["l"] for info in model.ep_info_buffer] == [steps] * EPISODES
    buffer = model.replay_buffer
    n = buffer.pos
    assert n == EPISODES * steps
    ends = np.flatnonzero(buffer.dones[:n, 0])
    assert ends.tolist() == [steps * (k + 1) - 1 for k in range(EPISODES)]
    assert buffer.timeouts[:n, 0][ends].all() and buffer.timeouts[:n, 0].sum() == EPISODES

    # what SB3 stored is our observation: the space's shape and dtype, inside its bounds
    space = env.observation_space
    stored = buffer.observations[:n, 0]
    assert stored.shape[1:] == space.shape and stored.dtype == space.dtype
    assert all(space.contains(o) for o in stored)
    assert np.isfinite(buffer.rewards[:n]).all()

    obs, _ = env.reset(seed=1)
    action, state = model.predict(obs, deterministic=True)  # SB3's (action, state) convention
    assert state is None and env.action_space.contains(int(action))
    env.close()
