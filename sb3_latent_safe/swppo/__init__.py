"""SWPPO: model-free PPO with the state-wise barrier on CNN features of real states (the paper's SW-PPO ablation)."""

from sb3_latent_safe.swppo.policies import BarrierActorCriticCnnPolicy, BarrierActorCriticPolicy, CnnPolicy, MlpPolicy
from sb3_latent_safe.swppo.swppo import SWPPO

__all__ = ["SWPPO", "BarrierActorCriticCnnPolicy", "BarrierActorCriticPolicy", "CnnPolicy", "MlpPolicy"]
