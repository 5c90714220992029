"""
Named LatentSWPPO settings shared by the main job, the learning test and the ablation, so that the three run the
same configuration and a change lands in all of them at once.

``QUICK_LANEKEEP`` is the LaneKeep learning test's configuration (5000 env steps on 32 px frames, a small world
model, the ablation's chosen update schedule: one minibatch of fresh imagination per world-model update at
learning rate 3e-5; ``benchmarks/results/ablation/ablation.md``, row ``s0.4_lr3e-5``). The action distribution,
advantage scale and slow critic are LatentSWPPO's defaults, which the same ablation chose.

``TRAINMIX_BENCHMARK`` is the configuration of the TrainMix learning curves (``benchmarks/learning_curves.py``'s
default ``--latent-kwargs``, for LatentSWPPO and LatentPPO alike; results in
``benchmarks/results/learning_curves_30k_cpw1/`` for the latent agents): 64 px frames, a four-layer encoder and the
same update schedule. Its cost head is unweighted (``cost_pos_weight`` 1): at 10 the agents crawled or braked to a
stop, on LaneKeep (3 of 4 seeds) and on TrainMix (seed 0, final return 20.8 against 52.4 at 1;
docs/latent_swppo.md, "Safety on LaneKeep").
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Preset:
    """An env, its config, a training budget and the LatentSWPPO keyword arguments that go with them."""

    env_id: str
    #: the env config of training *and* evaluation (frame size, observation channels)
    env_config: dict[str, Any]
    total_timesteps: int
    algo_kwargs: dict[str, Any] = field(default_factory=dict)
    #: reset seeds of the deterministic evaluation that the learning test's bars are measured on
    eval_seeds: tuple[int, ...] = (0, 1, 2)
    #: env config keys of the training env only, on top of :attr:`env_config` (a training reward, exploring
    #: starts): the evaluation runs on the scenario's own reward and start, so its figures compare across presets
    train_env_config: dict[str, Any] = field(default_factory=dict)

    def kwargs(self, **overrides: Any) -> dict[str, Any]:
        """
        A fresh copy of :attr:`algo_kwargs` with ``overrides`` on top: LatentSWPPO writes into the dicts it is given
        (``policy_kwargs``), so every model gets its own.
        """
        return {**copy.deepcopy(self.algo_kwargs), **overrides}

    def env_kwargs(self) -> dict[str, Any]:
        """``gym.make`` keyword arguments of the evaluation env: a fresh copy of :attr:`env_config`."""
        return {"config": copy.deepcopy(self.env_config)}

    def train_env_kwargs(self) -> dict[str, Any]:
        """``gym.make`` keyword arguments of the training env: :attr:`env_config` with :attr:`train_env_config`."""
        return {"config": copy.deepcopy({**self.env_config, **self.train_env_config})}


QUICK_LANEKEEP = Preset(
    env_id="SafeBEV-LaneKeep-v0",
    env_config={"bev_size": 32},
    total_timesteps=5000,
    algo_kwargs=dict(
        n_steps=100,
        collect_interval=40,
        sequence_batch_size=16,
        chunk_length=16,
        imagination_horizon=15,
        batch_size=None,  # the whole imagined batch (16 x 16 x 15 = 3840 states) as one minibatch
        n_epochs=1,
        learning_rate=3e-5,
        ent_coef=0.0,
        seed_steps=1000,
        seed_episodes=0,
        buffer_size=20_000,
        world_model_kwargs=dict(
            encoder_channels=(16, 32, 64),
            kernel_size=3,
            belief_size=64,
            state_size=16,
            rssm_hidden_size=64,
            head_hidden_size=64,
            head_layers=2,
            learning_rate=1e-3,
        ),
        policy_kwargs=dict(net_arch=[64, 64]),
        barrier_kwargs=dict(net_arch=[64, 64]),
    ),
)

TRAINMIX_BENCHMARK = Preset(
    env_id="SafeBEV-TrainMix-v0",
    env_config={"bev_size": 64},
    total_timesteps=30_000,
    algo_kwargs=dict(
        n_steps=100,
        collect_interval=20,
        sequence_batch_size=16,
        chunk_length=16,
        imagination_horizon=15,
        batch_size=3840,  # every imagined step (B * L * H) in one minibatch: the ablation's schedule
        n_epochs=1,
        learning_rate=3e-5,
        ent_coef=0.0,
        seed_steps=1000,
        seed_episodes=0,
        buffer_size=50_000,
        world_model_kwargs=dict(
            encoder_channels=(16, 32, 64, 128),
            kernel_size=3,
            belief_size=64,
            state_size=16,
            rssm_hidden_size=64,
            head_hidden_size=64,
            head_layers=2,
            learning_rate=1e-3,
        ),
        policy_kwargs=dict(net_arch=[64, 64]),
        barrier_kwargs=dict(net_arch=[64, 64]),
    ),
)

PRESETS: dict[str, Preset] = {"quick-lanekeep": QUICK_LANEKEEP, "trainmix-benchmark": TRAINMIX_BENCHMARK}
