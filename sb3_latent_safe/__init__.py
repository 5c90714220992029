"""sb3-latent-safe: safe model-based RL for autonomous driving on Stable-Baselines3.

Importing the package registers the ``SafeBEV-*`` gymnasium ids.
"""

from sb3_latent_safe import envs  # noqa: F401  (registers the SafeBEV-* ids)
from sb3_latent_safe.latent_swppo import LatentPPO, LatentSWPPO
from sb3_latent_safe.ppo_lagrangian import PPOLagrangian
from sb3_latent_safe.roach_ppo import RoachPPO
from sb3_latent_safe.swppo import SWPPO
from sb3_latent_safe.version import __version__

__all__ = ["SWPPO", "LatentPPO", "LatentSWPPO", "PPOLagrangian", "RoachPPO", "__version__", "envs"]
