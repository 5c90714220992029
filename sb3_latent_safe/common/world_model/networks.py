"""Old path of :mod:`sb3_latent_safe.common.latent.world_model.networks`: imports and pickled checkpoints name it."""

from sb3_latent_safe.common.latent.world_model.networks import (
    ACTIVATIONS,
    INPLACE_ACTIVATIONS,
    ConvDecoder,
    ConvEncoder,
    dense,
    mlp,
)

__all__ = [
    "ACTIVATIONS",
    "INPLACE_ACTIVATIONS",
    "ConvDecoder",
    "ConvEncoder",
    "dense",
    "mlp",
]
