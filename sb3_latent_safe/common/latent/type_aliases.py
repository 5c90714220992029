"""Types shared by the world model, its sequence replay buffer and the latent algorithms that use them."""

from typing import NamedTuple

import torch as th

__all__ = ["SequenceBatch"]


class SequenceBatch(NamedTuple):
    """
    ``B`` chunks of ``L`` consecutive real steps, as sampled by
    :class:`sb3_latent_safe.common.latent.sequence_replay_buffer.SequenceReplayBuffer` (Dreamer's row convention).

    Row ``t`` of a chunk is ``(o_t, a_{t-1}, r_t, c_t, is_first_t, is_terminal_t)``: the frame, the
    action that led to it, and the reward and cost received on arriving at it. On an ``is_first`` row
    (the first frame of an episode) the action, reward and cost are zeros. A chunk may span several
    episodes; ``is_first`` tells the RSSM where to reset.

    :param observations: frames ``(B, L, C, H, W)``, ``uint8``
    :param actions: ``a_{t-1}`` ``(B, L, A)``, ``float32``
    :param rewards: ``r_t`` ``(B, L)``, ``float32``
    :param costs: ``c_t`` in [0, 1] ``(B, L)``, ``float32``
    :param is_first: ``(B, L)``, ``bool``
    :param is_terminal: ``(B, L)``, ``bool`` (a true termination; a time-limit truncation is not terminal)
    """

    observations: th.Tensor
    actions: th.Tensor
    rewards: th.Tensor
    costs: th.Tensor
    is_first: th.Tensor
    is_terminal: th.Tensor
