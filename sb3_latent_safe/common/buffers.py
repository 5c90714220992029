"""Old path of :mod:`sb3_latent_safe.common.latent.sequence_replay_buffer`: imports and pickled checkpoints name it."""

from sb3_latent_safe.common.latent.sequence_replay_buffer import SequenceReplayBuffer, available_memory_bytes

__all__ = [
    "SequenceReplayBuffer",
    "available_memory_bytes",
]
