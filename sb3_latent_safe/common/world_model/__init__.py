"""Old path of :mod:`sb3_latent_safe.common.latent.world_model`: imports and pickled checkpoints name it."""

from sb3_latent_safe.common.latent.world_model import (
    LOSS_TERMS,
    PRESETS,
    RSSM,
    ConvDecoder,
    ConvEncoder,
    LatentWorldModel,
    RSSMState,
    WorldModelConfig,
    WorldModelLoss,
    binary_iou,
    gaussian_kl,
    kl_balance_loss,
    mlp,
    reconstruction_loss,
    roc_auc,
)

__all__ = [
    "LOSS_TERMS",
    "PRESETS",
    "RSSM",
    "ConvDecoder",
    "ConvEncoder",
    "LatentWorldModel",
    "RSSMState",
    "WorldModelConfig",
    "WorldModelLoss",
    "binary_iou",
    "gaussian_kl",
    "kl_balance_loss",
    "mlp",
    "reconstruction_loss",
    "roc_auc",
]
