"""Old path of :mod:`sb3_latent_safe.common.latent.world_model.world_model`: imports and pickled checkpoints name it."""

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
    "LatentWorldModel",
    "WorldModelConfig",
    "WorldModelLoss",
]
