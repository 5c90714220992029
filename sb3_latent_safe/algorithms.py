"""
The algorithms this package knows by name: ours, and the stock SB3 baselines they are compared with.

One table for every entry point that takes ``--algo`` (the RL Zoo hook, the evaluation CLI, the benchmarks), so
that a name means the same class everywhere. Names follow the RL Zoo's (lower-case, underscores).
"""

from __future__ import annotations

import difflib

from stable_baselines3 import PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_latent_safe.latent_swppo import LatentPPO, LatentSWPPO
from sb3_latent_safe.ppo_lagrangian import PPOLagrangian
from sb3_latent_safe.roach_ppo import RoachPPO
from sb3_latent_safe.swppo import SWPPO

#: ours first, then the stock SB3 baselines (trained unchanged, with ``CnnPolicy`` and frame stacking)
ALGORITHMS: dict[str, type[BaseAlgorithm]] = {
    "latent_swppo": LatentSWPPO,
    "latent_ppo": LatentPPO,
    "swppo": SWPPO,
    "ppo_lagrangian": PPOLagrangian,
    "roach_ppo": RoachPPO,
    "ppo": PPO,
    "sac": SAC,
}

#: the algorithms that keep a latent state and act from single frames (no frame stacking needed)
RECURRENT_ALGORITHMS = frozenset({"latent_swppo", "latent_ppo"})


def get_algorithm(name: str) -> type[BaseAlgorithm]:
    """The class registered as ``name``; an unknown name raises ``ValueError`` listing the known ones."""
    try:
        return ALGORITHMS[name]
    except KeyError:
        close = difflib.get_close_matches(name, ALGORITHMS, n=3)
        hint = f" Did you mean {', '.join(map(repr, close))}?" if close else ""
        raise ValueError(f"Unknown algorithm {name!r}.{hint} Known algorithms: {', '.join(ALGORITHMS)}.") from None
