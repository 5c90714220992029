"""PPOLagrangian: PPO with a cost critic and a learned Lagrange multiplier on the episode cost (the CMDP baseline)."""

from sb3_latent_safe.ppo_lagrangian.policies import CnnPolicy, CostActorCriticCnnPolicy, CostActorCriticPolicy, MlpPolicy
from sb3_latent_safe.ppo_lagrangian.ppo_lagrangian import PPOLagrangian

__all__ = ["CnnPolicy", "CostActorCriticCnnPolicy", "CostActorCriticPolicy", "MlpPolicy", "PPOLagrangian"]
