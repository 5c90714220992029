"""
The start-up hook that teaches the RL Zoo our algorithms (stdlib only: it runs in every Python start-up).

The installed ``sb3_latent_safe_zoo.pth`` holds this file's source in one line and runs it from
``site`` (see ``sb3_latent_safe/_build.py``). It imports nothing and leaves ``sys.modules`` unchanged:
it only puts one :class:`ZooHookFinder` at the front of ``sys.meta_path``. That finder answers for the
single name ``rl_zoo3``: it lets the regular finders locate the package, and once the package's
``__init__`` has run (``rl_zoo3.ALGOS`` exists, ``train()`` has not built its parser yet) it calls
:func:`sb3_latent_safe.zoo.register`. Every other import goes past it with one string comparison.

``SB3_LATENT_SAFE_NO_ZOO_HOOK=1`` in the environment turns the hook off (no finder is installed).
"""

import sys

#: the module whose import triggers the registration
TARGET = "rl_zoo3"
#: set to a non-empty value other than "0" to keep the finder off sys.meta_path
DISABLE_VARIABLE = "SB3_LATENT_SAFE_NO_ZOO_HOOK"


class _RegisterAfterExec:
    """Loader wrapper: runs the real loader, hands the module its real loader back, then registers."""

    def __init__(self, loader):
        self.loader = loader

    def __getattr__(self, name):
        return getattr(self.loader, name)

    def create_module(self, spec):
        return self.loader.create_module(spec)

    def exec_module(self, module):
        try:
            self.loader.exec_module(module)
        finally:
            # From here on, rl_zoo3 looks exactly as if no hook had been there.
            module.__loader__ = self.loader
            if getattr(module, "__spec__", None) is not None:
                module.__spec__.loader = self.loader
        _register(module)


def _register(module):
    try:
        from sb3_latent_safe.zoo.register import register
    except Exception as exc:  # a broken sb3_latent_safe must not break the zoo's own algorithms
        _warn(module, "could not import sb3_latent_safe.zoo", exc)
        return
    try:
        register()
    except Exception as exc:
        _warn(module, "sb3_latent_safe.zoo.register() failed", exc)


def _warn(module, what, exc):
    import warnings

    version = getattr(module, "__version__", "?")
    warnings.warn(
        f"{what} ({type(exc).__name__}: {exc}); rl_zoo3 {version} runs without the sb3_latent_safe algorithms. "
        f"Check `python -c 'import sb3_latent_safe.zoo'` and the supported rl_zoo3 range of sb3-latent-safe; "
        f"set {DISABLE_VARIABLE}=1 to turn the hook off.",
        RuntimeWarning,
        stacklevel=2,
    )


class ZooHookFinder:
    """A meta-path finder that finds nothing itself: it wraps the loader of ``rl_zoo3`` (see the module docstring)."""

    #: lets tests, and a second copy of the hook, recognise the finder without importing anything
    sb3_latent_safe_zoo_hook = True

    def find_spec(self, fullname, path=None, target=None):
        if fullname != TARGET:
            return None
        for finder in sys.meta_path:
            if getattr(finder, "sb3_latent_safe_zoo_hook", False):
                continue
            find_spec = getattr(finder, "find_spec", None)
            if find_spec is None:
                continue
            spec = find_spec(fullname, path, target)
            if spec is not None:
                break
        else:
            return None
        if spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return None
        spec.loader = _RegisterAfterExec(spec.loader)
        return spec

    def __repr__(self):
        return "<sb3_latent_safe ZooHookFinder (registers the algorithms when rl_zoo3 is imported)>"


def install():
    """Put one :class:`ZooHookFinder` first on ``sys.meta_path`` (idempotent; nothing if the hook is disabled)."""
    import os

    if os.environ.get(DISABLE_VARIABLE, "0") not in ("", "0"):
        return
    if any(getattr(finder, "sb3_latent_safe_zoo_hook", False) for finder in sys.meta_path):
        return
    sys.meta_path.insert(0, ZooHookFinder())


if __name__ == "sb3_latent_safe_zoo_hook":  # run from the .pth line, not imported as a module
    install()
