"""Latent SW-PPO (paper Algorithm 1) and its barrier-free ablation Latent PPO, with their ``BEVPolicy``."""

from sb3_latent_safe.latent_swppo.latent_swppo import LatentPPO, LatentSWPPO
from sb3_latent_safe.latent_swppo.policies import BEVPolicy

__all__ = ["BEVPolicy", "LatentPPO", "LatentSWPPO"]
