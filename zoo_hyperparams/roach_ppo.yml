# RoachPPO (PPO with a Beta action distribution and Roach's exploration loss) in the RL Zoo:
#   python -m rl_zoo3.train --algo roach_ppo --env SafeBEV-Highway-v0 -P
#
# Keyed by env id; `default:` serves every other id. Found without --conf-file (sb3_latent_safe.zoo).
# Tuning status: NOT tuned. The PPO part is that of the stock-PPO runs (zoo_hyperparams/ppo.yml); the safety
# parameters are left at the class defaults (not listed here), and --optimize never samples them
# (sb3_latent_safe/zoo/samplers.py). frame_stack 4: a model-free policy sees speed only from stacked frames.
# n_timesteps is a short smoke budget; pass -n for real runs.
#
# Episode cost in the logs: CostMonitor outside the zoo's Monitor adds `c` to the episode info,
# ZooEpisodeCostCallback logs rollout/ep_cost_mean and rollout/cost_rate.

default: &roach_ppo_bev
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

SafeBEV-Highway-v0: *roach_ppo_bev
SafeBEV-Roundabout-v0: *roach_ppo_bev
SafeBEV-Intersection-v0: *roach_ppo_bev
SafeBEV-TrainMix-v0: *roach_ppo_bev
SafeBEV-LaneKeep-v0: *roach_ppo_bev
