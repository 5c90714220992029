"""
RL Zoo integration: ``python -m rl_zoo3.train --algo latent_swppo --env SafeBEV-Highway-v0`` after ``pip install``.

See :mod:`sb3_latent_safe.zoo.register` for the mechanism and ``zoo/_finder.py`` for the start-up hook.
"""

from sb3_latent_safe.zoo.register import (
    ZooCompatibilityError,
    compatibility_problems,
    hyperparams_dir,
    hyperparams_file,
    our_algorithms,
    register,
)

__all__ = [
    "ZooCompatibilityError",
    "compatibility_problems",
    "hyperparams_dir",
    "hyperparams_file",
    "our_algorithms",
    "register",
]
