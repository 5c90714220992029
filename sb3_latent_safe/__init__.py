"""sb3-latent-safe: safe model-based RL for autonomous driving on Stable-Baselines3."""

from sb3_latent_safe.version import __version__

__all__ = ["__version__"]
