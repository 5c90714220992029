"""
``python -m sb3_latent_safe.evaluate``: the evaluation CLI, whose code is :mod:`sb3_latent_safe.evaluation.cli`.

This module forwards to it, so that the command and ``from sb3_latent_safe.evaluate import ...`` keep working:
the CLI's public names are re-exported, and any other name (``run_driver_episode``, ...) is looked up there.
"""

from typing import Any

from sb3_latent_safe.evaluation import cli as _cli
from sb3_latent_safe.evaluation.cli import *  # noqa: F403
from sb3_latent_safe.evaluation.cli import __all__  # noqa: F401


def __getattr__(name: str) -> Any:
    return getattr(_cli, name)


if __name__ == "__main__":
    _cli.main()
