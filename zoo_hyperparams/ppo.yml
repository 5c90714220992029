# Stock SB3 PPO on our SafeBEV-* envs:  python -m rl_zoo3.train --algo ppo --env SafeBEV-Highway-v0 -P
#
# Used only for SafeBEV-* ids (sb3_latent_safe.zoo points the zoo here when no --conf-file is given); every other
# env keeps rl_zoo3's own ppo.yml. Keyed by env id; `default:` serves SafeBEV ids not listed.
# Tuning status: NOT tuned. The settings are those of the stock-PPO learnability runs (sb3_latent_safe/train.py,
# benchmarks/learning_curves.py: CnnPolicy, n_steps 256, n_epochs 4). frame_stack 4: a single BEV frame shows
# neither speed nor speed limit, and PPO has no memory (docs/design.md section 3). n_timesteps is a short smoke budget;
# pass -n for real runs (the learnability report used 50k steps).
#
# Episode cost in the logs: CostMonitor outside the zoo's Monitor adds `c` to the episode info,
# ZooEpisodeCostCallback logs rollout/ep_cost_mean and rollout/cost_rate.

default: &ppo_bev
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

SafeBEV-Highway-v0: *ppo_bev
SafeBEV-Roundabout-v0: *ppo_bev
SafeBEV-Intersection-v0: *ppo_bev
SafeBEV-TrainMix-v0: *ppo_bev
SafeBEV-LaneKeep-v0: *ppo_bev
