"""Old path of :mod:`sb3_latent_safe.common.latent.world_model.metrics`: imports and pickled checkpoints name it."""

from sb3_latent_safe.common.latent.world_model.metrics import binary_iou, roc_auc

__all__ = [
    "binary_iou",
    "roc_auc",
]
