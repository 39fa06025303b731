"""Stable-Baselines3 as an external client of the environment's public API, unchanged."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import DQN
from stable_baselines3.common.env_checker import check_env

import cdrloa


@pytest.mark.filterwarnings("ignore:Your observation.*unconventional shape")
def test_sb3_env_checker_and_dqn_training():
    torch.set_num_threads(1)  # small nets on 2 cores: more threads only contend
    env = gym.make(cdrloa.ENV_ID, scenario="random", obs_mode="relative")
    check_env(env.unwrapped, warn=True)
    model = DQN(
        "MlpPolicy", env, learning_starts=500, buffer_size=10_000, batch_size=64,
        train_freq=4, target_update_interval=250, seed=0, verbose=0,
        policy_kwargs={"net_arch": [64, 64]},
    )  # fmt: skip
    model.learn(total_timesteps=3000)
    assert model.num_timesteps == 3000
    assert model._n_updates > 0  # it really trained
    obs, _ = env.reset(seed=1)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(int(action))
    q = model.q_net(model.q_net.obs_to_tensor(obs)[0]).detach().numpy()
    assert q.shape == (1, 4) and np.all(np.isfinite(q))
    env.close()
