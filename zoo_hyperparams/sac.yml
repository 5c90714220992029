# Stock SB3 SAC on our SafeBEV-* envs:  python -m rl_zoo3.train --algo sac --env SafeBEV-Highway-v0 -P
#
# Used only for SafeBEV-* ids (sb3_latent_safe.zoo points the zoo here when no --conf-file is given); every other
# env keeps rl_zoo3's own sac.yml. Keyed by env id; `default:` serves SafeBEV ids not listed.
# Tuning status: NOT tuned. The settings are those of sb3_latent_safe/train.py: CnnPolicy, a 50k replay buffer
# stored once (optimize_memory_usage; 1e6 stacked image transitions would not fit in 24 GiB), frame_stack 4
# (a single BEV frame shows no speed). n_timesteps is a short smoke budget; pass -n for real runs.
#
# Episode cost in the logs: CostMonitor outside the zoo's Monitor adds `c` to the episode info,
# ZooEpisodeCostCallback logs rollout/ep_cost_mean and rollout/cost_rate.

default: &sac_bev
  policy: CnnPolicy
  n_timesteps: 3000
  n_envs: 1
  frame_stack: 4
  env_wrapper: sb3_latent_safe.common.monitor.CostMonitor
  callback: sb3_latent_safe.zoo.callbacks.ZooEpisodeCostCallback
  buffer_size: 50000
  optimize_memory_usage: true
  replay_buffer_kwargs: "dict(handle_timeout_termination=False)"
  learning_starts: 1000

SafeBEV-Highway-v0: *sac_bev
SafeBEV-Roundabout-v0: *sac_bev
SafeBEV-Intersection-v0: *sac_bev
SafeBEV-TrainMix-v0: *sac_bev
SafeBEV-LaneKeep-v0: *sac_bev
