"""Old path of :mod:`sb3_latent_safe.common.latent.type_aliases`: imports and pickled checkpoints name it."""

from sb3_latent_safe.common.latent.type_aliases import SequenceBatch

__all__ = [
    "SequenceBatch",
]
