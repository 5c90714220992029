"""
The start-up hook that teaches the RL Zoo our algorithms (stdlib only: it runs at every Python start-up).

The installed ``sb3_latent_safe_zoo.pth`` holds this file's code (docstrings dropped) in one line and runs it from
``site`` (see ``sb3_latent_safe/_build.py``). It imports nothing, so ``sys.modules`` stays as it was: it only puts
one :class:`ZooHookFinder` at the front of ``sys.meta_path``. Every import then costs one string comparison more.
When ``rl_zoo3`` itself is imported, the finder hands over to :func:`sb3_latent_safe.zoo._hook.find_spec`, which
runs :func:`sb3_latent_safe.zoo.register` once the package's ``__init__`` has run. Keep this file small: it is
compiled at every start-up.

``SB3_LATENT_SAFE_NO_ZOO_HOOK=1`` in the environment keeps the finder off ``sys.meta_path``.
"""

import os
import sys

TARGET = "rl_zoo3"
DISABLE_VARIABLE = "SB3_LATENT_SAFE_NO_ZOO_HOOK"


class ZooHookFinder:
    """Finds nothing itself: for ``rl_zoo3`` it returns the regular spec with a loader that registers after it."""

    sb3_latent_safe_zoo_hook = True

    def find_spec(self, fullname, path=None, target=None):
        if fullname != TARGET:
            return None
        try:
            from sb3_latent_safe.zoo._hook import find_spec
        except Exception as exc:  # a broken sb3_latent_safe must not break the zoo's own algorithms
            import warnings

            warnings.warn(
                f"sb3_latent_safe could not register with rl_zoo3 ({type(exc).__name__}: {exc}); "
                f"set {DISABLE_VARIABLE}=1 to turn its hook off",
                RuntimeWarning,
                stacklevel=2,
            )
            return None
        return find_spec(fullname, path, target)

    def __repr__(self):
        return "<sb3_latent_safe ZooHookFinder (registers the algorithms when rl_zoo3 is imported)>"


def install():
    """Put one :class:`ZooHookFinder` first on ``sys.meta_path`` (idempotent; nothing if the hook is disabled)."""
    if os.environ.get(DISABLE_VARIABLE, "0") in ("", "0") and not any(
        getattr(finder, "sb3_latent_safe_zoo_hook", False) for finder in sys.meta_path
    ):
        sys.meta_path.insert(0, ZooHookFinder())


if __name__ == "sb3_latent_safe_zoo_hook":  # run from the .pth line, not imported as a module
    install()
