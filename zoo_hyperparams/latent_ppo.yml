# LatentPPO (LatentSWPPO with the barrier off, the paper's ablation) in the RL Zoo:
#   python -m rl_zoo3.train --algo latent_ppo --env SafeBEV-Highway-v0 -P
#
# Keyed by env id; `default:` serves every other id. Found without --conf-file (sb3_latent_safe.zoo).
# Tuning status: NOT tuned. The networks are the CPU-sized configuration of benchmarks/learning_curves.py
# (latent_kwargs); the update schedule (n_steps 500, collect_interval 3, sequence_batch_size 8, seed_steps 500)
# and n_timesteps 2000 are a short CPU budget so that the README's main job ends in a few minutes on 2 cores:
# a smoke run, not a result (one actor update after each world-model update, so that it reaches the actor at all).
# For real runs raise n_timesteps (-n 200000) and use the benchmark's schedule (TRAINMIX_BENCHMARK):
# -params n_steps:100 collect_interval:60 policy_update_interval:3 sequence_batch_size:16 seed_steps:1000
# barrier_coef is 0 (the ablation); the barrier is still trained as a probe with the same eta and alpha. --optimize
# never samples them (sb3_latent_safe/zoo/samplers.py).
#
# Actor and schedule: LatentSWPPO's defaults, picked by the LaneKeep ablation and run on TrainMix (docs/latent_swppo_results.md):
# the bounded normal actor (DreamerV3's), per-minibatch advantages, a slow critic, and one PPO minibatch of fresh
# imagination per actor update (batch_size left to its default, every imagined step) at learning rate 1e-4, with the
# Lagrange multiplier on the imagined cost at a cost rate of 0.02 per step (not in the paper; null turns it off).
#
# Episode cost in the logs: rl_zoo3 wraps envs in SB3's Monitor (no cost); CostMonitor outside it adds `c` to the
# episode info, ZooEpisodeCostCallback logs rollout/ep_cost_mean and rollout/cost_rate and sums the run up.

default: &latent_cpu
  policy: BEVPolicy
  n_timesteps: 2000
  n_envs: 1
  env_wrapper: sb3_latent_safe.common.monitor.CostMonitor
  callback: sb3_latent_safe.zoo.callbacks.ZooEpisodeCostCallback
  n_steps: 500
  collect_interval: 3
  seed_steps: 500
  seed_episodes: 0
  sequence_batch_size: 8
  chunk_length: 16
  imagination_horizon: 15
  n_epochs: 1
  policy_update_interval: 1
  learning_rate: 0.0001
  ent_coef: 0.0
  cost_rate_limit: 0.02
  lagrangian_kp: 10.0  # the PI form of the multiplier (docs/latent_swppo_results.md, 2026-12-24)
  buffer_size: 50000
  barrier_coef: 0.0
  eta: 0.1
  alpha: 0.2
  world_model_kwargs:
    encoder_channels: [16, 32, 64, 128]
    kernel_size: 3
    belief_size: 64
    state_size: 16
    rssm_hidden_size: 64
    head_hidden_size: 64
    head_layers: 2
    learning_rate: 0.001
    cost_pos_weight: 1.0  # 10 made the agents crawl (docs/latent_swppo_results.md, "Safety on LaneKeep")
  policy_kwargs: "dict(net_arch=[64, 64])"
  barrier_kwargs:
    net_arch: [64, 64]

SafeBEV-Highway-v0: *latent_cpu
SafeBEV-Roundabout-v0: *latent_cpu
SafeBEV-Intersection-v0: *latent_cpu
SafeBEV-TrainMix-v0: *latent_cpu

# No traffic: a shorter seed phase is enough.
SafeBEV-LaneKeep-v0:
  <<: *latent_cpu
  seed_steps: 250
