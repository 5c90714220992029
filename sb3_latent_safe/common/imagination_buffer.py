"""Old path of :mod:`sb3_latent_safe.common.latent.imagination_buffer`: imports and pickled checkpoints name it."""

from sb3_latent_safe.common.latent.imagination_buffer import ImaginationBuffer, ImaginationBufferSamples

__all__ = [
    "ImaginationBuffer",
    "ImaginationBufferSamples",
]
