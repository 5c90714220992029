"""Stock SB3 PPO and SAC run unchanged on every SafeBEV id, with episode costs logged."""

from __future__ import annotations

import pytest
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.vec_env import VecFrameStack

from sb3_latent_safe.common.callbacks import EpisodeCostCallback
from sb3_latent_safe.common.monitor import make_cost_vec_env
from sb3_latent_safe.envs import SCENARIOS

ENV_IDS = sorted(SCENARIOS)
TINY_CNN = {"net_arch": [32], "features_extractor_kwargs": {"features_dim": 32}}


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_stock_ppo_cnn_runs(env_id):
    env = VecFrameStack(make_cost_vec_env(env_id, n_envs=1, seed=0), n_stack=4)
    model = PPO("CnnPolicy", env, n_steps=100, batch_size=50, n_epochs=1, policy_kwargs=TINY_CNN, seed=0)
    callback = EpisodeCostCallback()
    model.learn(200, callback=callback)
    assert model.num_timesteps >= 200
    assert callback.total_steps == model.num_timesteps  # every step's info["cost"] was read
    env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_stock_sac_cnn_runs(env_id):
    env = VecFrameStack(make_cost_vec_env(env_id, n_envs=1, seed=0), n_stack=4)
    model = SAC(
        "CnnPolicy", env, buffer_size=10_000, learning_starts=180, batch_size=16, policy_kwargs=TINY_CNN, seed=0
    )
    callback = EpisodeCostCallback()
    model.learn(200, callback=callback)
    assert model.num_timesteps == 200 and callback.total_steps == 200
    assert model.replay_buffer.size() == 200
    env.close()
