"""
The parts of ``common`` that only the latent (world-model) algorithms, LatentSWPPO and LatentPPO, use
(docs/design.md sections 4 and 5); the model-free algorithms never import this package.

- :mod:`.world_model`: the RSSM world model, its loss terms and held-out metrics;
- :mod:`.sequence_replay_buffer`: :class:`SequenceReplayBuffer`, the real steps sampled as chunks for the world model;
- :mod:`.type_aliases`: :class:`SequenceBatch`, one such sample;
- :mod:`.imagination_buffer`: :class:`ImaginationBuffer`, the imagined steps that PPO's loss reads.

The old paths (``common.world_model``, ``common.buffers``, ``common.type_aliases``, ``common.imagination_buffer``)
are shims that re-export these names, because pickled checkpoints name classes by module path.
"""
