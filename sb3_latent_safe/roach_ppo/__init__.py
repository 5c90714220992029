"""RoachPPO: PPO with a Beta-distribution policy and Roach's exploration loss (a baseline of the paper)."""

from sb3_latent_safe.roach_ppo.policies import (
    BetaActorCriticCnnPolicy,
    BetaActorCriticPolicy,
    BetaDistribution,
    CnnPolicy,
    MlpPolicy,
)
from sb3_latent_safe.roach_ppo.roach_ppo import ExplorationRolloutBuffer, RoachPPO

__all__ = [
    "BetaActorCriticCnnPolicy",
    "BetaActorCriticPolicy",
    "BetaDistribution",
    "CnnPolicy",
    "ExplorationRolloutBuffer",
    "MlpPolicy",
    "RoachPPO",
]
