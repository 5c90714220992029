"""Old path of :mod:`sb3_latent_safe.common.latent.world_model.losses`: imports and pickled checkpoints name it."""

from sb3_latent_safe.common.latent.world_model.losses import (
    RECON_LOSSES,
    REWARD_TRANSFORMS,
    bernoulli_loss,
    bernoulli_targets,
    foreground_weights,
    gaussian_entropy,
    gaussian_kl,
    kl_balance_loss,
    masked_mean,
    reconstruction_loss,
    symexp,
    symlog,
)

__all__ = [
    "RECON_LOSSES",
    "REWARD_TRANSFORMS",
    "bernoulli_loss",
    "bernoulli_targets",
    "foreground_weights",
    "gaussian_entropy",
    "gaussian_kl",
    "kl_balance_loss",
    "masked_mean",
    "reconstruction_loss",
    "symexp",
    "symlog",
]
