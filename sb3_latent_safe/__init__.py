"""sb3-latent-safe: safe model-based RL for autonomous driving on Stable-Baselines3.

Importing the package registers the ``SafeBEV-*`` gymnasium ids, and nothing more: the algorithm classes (and with
them torch and Stable-Baselines3) are imported on first use, e.g. by ``from sb3_latent_safe import LatentSWPPO``, so
that an env-only user (``gym.make("sb3_latent_safe:SafeBEV-LaneKeep-v0")``) does not pay for them.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from sb3_latent_safe import envs  # noqa: F401  (registers the SafeBEV-* ids)
from sb3_latent_safe.version import __version__

if TYPE_CHECKING:  # for type checkers and IDEs; at run time these come from __getattr__
    from sb3_latent_safe.latent_swppo import LatentPPO, LatentSWPPO
    from sb3_latent_safe.ppo_lagrangian import PPOLagrangian
    from sb3_latent_safe.roach_ppo import RoachPPO
    from sb3_latent_safe.swppo import SWPPO

#: attribute -> the module that defines it, imported on first access
_LAZY_ATTRIBUTES = {
    "SWPPO": "sb3_latent_safe.swppo",
    "LatentPPO": "sb3_latent_safe.latent_swppo",
    "LatentSWPPO": "sb3_latent_safe.latent_swppo",
    "PPOLagrangian": "sb3_latent_safe.ppo_lagrangian",
    "RoachPPO": "sb3_latent_safe.roach_ppo",
}

__all__ = ["SWPPO", "LatentPPO", "LatentSWPPO", "PPOLagrangian", "RoachPPO", "__version__", "envs"]


def __getattr__(name: str) -> Any:
    """Import an algorithm class on first access (PEP 562), and keep it as a module attribute from then on."""
    module_name = _LAZY_ATTRIBUTES.get(name)
    if module_name is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module_name), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
