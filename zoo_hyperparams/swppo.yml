# SWPPO (model-free PPO + state-wise barrier on CNN features, the paper's ablation) in the RL Zoo:
#   python -m rl_zoo3.train --algo swppo --env SafeBEV-Highway-v0 -P
#
# Keyed by env id; `default:` serves every other id. Found without --conf-file (sb3_latent_safe.zoo).
# Tuning status: NOT tuned. The PPO part is that of the stock-PPO runs (zoo_hyperparams/ppo.yml); the safety
# parameters are the class defaults: violation_penalty_coef (the weight of the barrier-violation penalty in the
# reward; called barrier_coef before, which is LatentSWPPO's actor-loss weight), eta, alpha. --optimize never
# samples them (sb3_latent_safe/zoo/samplers.py). frame_stack 4: a model-free policy sees speed only from stacked
# frames.
# n_timesteps is a short smoke budget; pass -n for real runs.
#
# Episode cost in the logs: CostMonitor outside the zoo's Monitor adds `c` to the episode info,
# ZooEpisodeCostCallback logs rollout/ep_cost_mean and rollout/cost_rate.

default: &swppo_bev
  policy: CnnPolicy
  n_timesteps: 5000
  n_envs: 1
  frame_stack: 4
  env_wrapper: sb3_latent_safe.common.monitor.CostMonitor
  callback: sb3_latent_safe.zoo.callbacks.ZooEpisodeCostCallback
  n_steps: 256
  batch_size: 256
  n_epochs: 4
  learning_rate: 0.0003
  violation_penalty_coef: 10.0
  eta: 0.1
  alpha: 0.2

SafeBEV-Highway-v0: *swppo_bev
SafeBEV-Roundabout-v0: *swppo_bev
SafeBEV-Intersection-v0: *swppo_bev
SafeBEV-TrainMix-v0: *swppo_bev
SafeBEV-LaneKeep-v0: *swppo_bev
