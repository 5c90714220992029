"""Stock SB3 PPO and SAC run unchanged on every SafeBEV id, with episode costs logged."""

from __future__ import annotations

import pytest
from helpers import stock_tiny_cnn
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.vec_env import VecFrameStack

from sb3_latent_safe.common.callbacks import EpisodeCostCallback
from sb3_latent_safe.common.monitor import make_cost_vec_env
from sb3_latent_safe.envs import SCENARIOS

#: one highway, one urban and the light scenario run in the default suite, the others in the slow one (each run is
#: mostly the env's start-up; the default suite stays under 10 minutes)
DEFAULT_SUITE_IDS = ("SafeBEV-Highway-v0", "SafeBEV-Intersection-v0", "SafeBEV-LaneKeep-v0")
ENV_IDS = [
    env_id if env_id in DEFAULT_SUITE_IDS else pytest.param(env_id, marks=pytest.mark.slow) for env_id in sorted(SCENARIOS)
]


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_stock_ppo_cnn_runs(env_id):
    env = VecFrameStack(make_cost_vec_env(env_id, n_envs=1, seed=0), n_stack=4)
    model = PPO("CnnPolicy", env, n_steps=100, batch_size=50, n_epochs=1, policy_kwargs=stock_tiny_cnn(), seed=0)
    callback = EpisodeCostCallback()
    model.learn(200, callback=callback)
    assert model.num_timesteps >= 200
    assert callback.total_steps == model.num_timesteps  # every step's info["cost"] was read
    env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_stock_sac_cnn_runs(env_id):
    env = VecFrameStack(make_cost_vec_env(env_id, n_envs=1, seed=0), n_stack=4)
    model = SAC(
        "CnnPolicy", env, buffer_size=10_000, learning_starts=180, batch_size=16, policy_kwargs=stock_tiny_cnn(), seed=0
    )
    callback = EpisodeCostCallback()
    model.learn(200, callback=callback)
    assert model.num_timesteps == 200 and callback.total_steps == 200
    assert model.replay_buffer.size() == 200
    env.close()


def test_sac_replay_buffer_of_the_shipped_settings_fits_in_memory():
    # SB3's default SAC buffer (1e6 transitions, observations and next observations) of 4 stacked 64x64x3 frames
    # needs 98 GB; the shipped zoo settings store each frame once in a buffer that fits a 24 GiB machine.
    import pathlib

    import numpy as np
    import yaml

    conf = yaml.safe_load((pathlib.Path(__file__).parents[1] / "zoo_hyperparams" / "sac.yml").read_text())["default"]
    env = VecFrameStack(make_cost_vec_env("SafeBEV-Highway-v0", n_envs=1, seed=0), n_stack=conf["frame_stack"])
    frame_bytes = int(np.prod(env.observation_space.shape))  # uint8
    assert 1_000_000 * 2 * frame_bytes > 24 * 2**30
    model = SAC(
        "CnnPolicy",
        env,
        buffer_size=conf["buffer_size"],
        optimize_memory_usage=conf["optimize_memory_usage"],
        replay_buffer_kwargs=eval(conf["replay_buffer_kwargs"]),  # the zoo evaluates this string the same way
        policy_kwargs=stock_tiny_cnn(),
    )
    buffer = model.replay_buffer
    next_obs = getattr(buffer, "next_observations", None)  # absent with optimize_memory_usage
    stored = buffer.observations.nbytes + (0 if next_obs is None else next_obs.nbytes)
    assert buffer.observations.dtype == np.uint8
    assert stored == conf["buffer_size"] * frame_bytes  # each frame once
    assert stored < 8 * 2**30
    env.close()
