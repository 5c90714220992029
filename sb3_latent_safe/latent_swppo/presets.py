"""
Named LatentSWPPO settings shared by the main job and the learning test, so that both run the same configuration
and a change lands in both at once (the ablation's rows start from their own written-out copy, ``BASE`` in
``benchmarks/ablation.py``, so that a row keeps its configuration when a preset moves on).

``QUICK_LANEKEEP`` is the LaneKeep learning test's configuration: 5000 env steps on 32 px frames with the speed
channel, a small world model, and the LaneKeep ablation's row ``s0.4_lr1e-4_minibatch_disc_spd_wm3_vstart_lag0.02``
(``benchmarks/results/ablation_arrival/ablation.md``): one minibatch of fresh imagination per actor update at
learning rate 1e-4, per-minibatch advantages, three world-model updates per actor update, training episodes
that start at a speed drawn from 0.3-1.3 x the limit on a reward whose completion term is discounted at gamma (the
evaluation runs from the fixed start on the default reward), and a Lagrange multiplier that prices the imagined
cost once the real cost rate exceeds 0.02 per step (without it two seeds of five held full throttle past the
limit). The action distribution and slow critic are LatentSWPPO's defaults (``benchmarks/results/ablation/ablation.md``).

``TRAINMIX_BENCHMARK`` is the configuration of the TrainMix learning curves (``benchmarks/learning_curves.py``'s
default ``--latent-kwargs``, for LatentSWPPO and LatentPPO alike; results in
``benchmarks/results/learning_curves_30k_kp/``): 64 px frames with the speed channel, a four-layer encoder and the
quick preset's schedule at half its world-model updates (60 per 100 real steps, an actor update after every third:
at 64 px the 120 would make 30k env steps about 5 h per seed), learning rate 1e-4, per-minibatch advantages, the
Lagrangian at a cost rate of 0.02 in its PI form (``lagrangian_kp`` 10: the price of the imagined cost rises at once
with the real cost rate instead of waiting for the integral; docs/latent_swppo_results.md, 2026-12-24), and in
training only the exploring start speeds and the discounted completion term (:attr:`Preset.train_env_config`;
``benchmarks/learning_curves.py`` takes the env parts as ``--env-config`` and ``--train-env-config``, spelled out in
the runs' commands). Its cost head is unweighted (``cost_pos_weight``
1): at 10 the agents crawled or braked to a stop, on LaneKeep (3 of 4 seeds) and on TrainMix (seed 0, final return
20.8 against 52.4 at 1; docs/latent_swppo_results.md, "Safety on LaneKeep"). Until 2026-12-18 it was 20 world-model updates
per 100 steps, each followed by an actor update, at learning rate 3e-5 with the percentile advantage scale, no
Lagrangian, on the scenarios' own reward and starts without the speed channel: the runs in
``benchmarks/results/learning_curves_30k_cpw1/`` and older, and the configuration that the speed figures of
``benchmarks/results/throughput.md`` and ``latent_profile.md`` are measured at (``collect_interval`` 20,
``policy_update_interval`` 1, ``learning_rate`` 3e-5, ``advantage_scale`` "percentile", ``cost_rate_limit`` None as
``--latent-kwargs`` give it back). Until 2026-12-24 the multiplier was the plain dual ascent (``lagrangian_kp`` 0):
the runs in ``benchmarks/results/learning_curves_30k_lag/`` and older, whose commands give it back with
``"lagrangian_kp": 0`` added to their ``--latent-kwargs``.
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
    # the ego's speed over the limit as one more BEV channel, in training and evaluation (env key bev_speed_channel)
    env_config={"bev_size": 32, "bev_speed_channel": True},
    total_timesteps=5000,
    algo_kwargs=dict(
        n_steps=100,
        # three world-model updates per actor update: the prior keeps up with the policy (row part _wm3)
        collect_interval=120,
        policy_update_interval=3,
        sequence_batch_size=16,
        chunk_length=16,
        imagination_horizon=15,
        batch_size=None,  # the whole imagined batch (16 x 16 x 15 = 3840 states) as one minibatch
        n_epochs=1,
        learning_rate=1e-4,
        advantage_scale="minibatch",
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
        # the Lagrangian on the imagined cost (row part _lag0.02): the barrier alone let seeds 1 and 2 speed
        cost_rate_limit=0.02,
    ),
    # training only: the completion term discounted at gamma (row part _disc) and exploring start speeds, 0.3-1.3 x
    # the limit (_vstart), which give the actor a throttle that depends on the speed; evaluated from the fixed start
    # on the scenario's own reward
    train_env_config={"reward_completion_discount": 0.99, "start_speed_range": [0.3, 1.3]},
)

TRAINMIX_BENCHMARK = Preset(
    env_id="SafeBEV-TrainMix-v0",
    env_config={"bev_size": 64, "bev_speed_channel": True},
    total_timesteps=30_000,
    algo_kwargs=dict(
        n_steps=100,
        collect_interval=60,
        policy_update_interval=3,
        sequence_batch_size=16,
        chunk_length=16,
        imagination_horizon=15,
        batch_size=3840,  # every imagined step (B * L * H) in one minibatch: the ablation's schedule
        n_epochs=1,
        learning_rate=1e-4,
        advantage_scale="minibatch",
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
        cost_rate_limit=0.02,
        # the PI form: on seeds 0-2 it priced the early cost bursts at once (learning_curves_30k_kp)
        lagrangian_kp=10.0,
    ),
    train_env_config={"reward_completion_discount": 0.99, "start_speed_range": [0.3, 1.3]},
)

PRESETS: dict[str, Preset] = {"quick-lanekeep": QUICK_LANEKEEP, "trainmix-benchmark": TRAINMIX_BENCHMARK}
