"""Old path of :mod:`sb3_latent_safe.common.latent.world_model.rssm`: imports and pickled checkpoints name it."""

from sb3_latent_safe.common.latent.world_model.rssm import RSSM, RSSMState

__all__ = [
    "RSSM",
    "RSSMState",
]
