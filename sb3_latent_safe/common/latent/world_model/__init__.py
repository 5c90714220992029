"""
Latent world model of Latent SW-PPO (paper section 4.2, Eq. 5; docs/design.md section 4).

- :class:`LatentWorldModel`: encoder, :class:`RSSM`, decoder, reward / cost / continuation heads and the loss;
- :class:`WorldModelConfig` and :data:`PRESETS` (``"default"`` for a CPU, ``"paper"`` for section 5.2's sizes);
- :class:`RSSMState`: the latent state ``(belief, mean, std, stoch)``;
- :mod:`~sb3_latent_safe.common.latent.world_model.losses`: the loss terms as pure functions;
- :mod:`~sb3_latent_safe.common.latent.world_model.metrics`: held-out diagnostics (ROC-AUC, IoU).
"""

from sb3_latent_safe.common.latent.world_model.losses import gaussian_kl, kl_balance_loss, reconstruction_loss
from sb3_latent_safe.common.latent.world_model.metrics import binary_iou, roc_auc
from sb3_latent_safe.common.latent.world_model.networks import ConvDecoder, ConvEncoder, mlp
from sb3_latent_safe.common.latent.world_model.rssm import RSSM, RSSMState
from sb3_latent_safe.common.latent.world_model.world_model import (
    LOSS_TERMS,
    PRESETS,
    LatentWorldModel,
    WorldModelConfig,
    WorldModelLoss,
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
