"""
What the start-up finder (``zoo/_finder.py``) hands over to when ``rl_zoo3`` is imported.

:func:`find_spec` asks the other finders for ``rl_zoo3``'s spec and wraps its loader: the real loader runs the
package's ``__init__`` (which builds ``ALGOS``), hands the module its real loader back, then
:func:`sb3_latent_safe.zoo.register` runs, before any of the zoo's scripts builds its parser.
"""

from __future__ import annotations

import sys
import warnings
from importlib.abc import Loader
from importlib.machinery import ModuleSpec
from types import ModuleType
from typing import Any

from sb3_latent_safe.zoo._finder import DISABLE_VARIABLE

__all__ = ["RegisterAfterExec", "find_spec"]


class RegisterAfterExec(Loader):
    """Loader wrapper: runs the real loader, hands the module its real loader back, then registers."""

    def __init__(self, loader: Any):
        self.loader = loader

    def __getattr__(self, name: str) -> Any:
        return getattr(self.loader, name)

    def create_module(self, spec: ModuleSpec) -> ModuleType | None:
        return self.loader.create_module(spec)

    def exec_module(self, module: ModuleType) -> None:
        try:
            self.loader.exec_module(module)
        finally:
            # From here on, rl_zoo3 looks exactly as if no hook had been there.
            module.__loader__ = self.loader
            spec = getattr(module, "__spec__", None)
            if spec is not None:
                spec.loader = self.loader
        register_or_warn(module)


def register_or_warn(module: ModuleType) -> None:
    """Run :func:`sb3_latent_safe.zoo.register`; a failure warns and leaves the zoo's own algorithms working."""
    try:
        from sb3_latent_safe.zoo.register import register

        register()
    except Exception as exc:
        version = getattr(module, "__version__", "?")
        warnings.warn(
            f"sb3_latent_safe.zoo.register() failed ({type(exc).__name__}: {exc}); rl_zoo3 {version} runs without the "
            "sb3_latent_safe algorithms. Check `python -c 'import sb3_latent_safe.zoo'` and the supported rl_zoo3 range "
            f"of sb3-latent-safe; set {DISABLE_VARIABLE}=1 to turn the hook off.",
            RuntimeWarning,
            stacklevel=2,
        )


def find_spec(fullname: str, path: Any = None, target: Any = None) -> ModuleSpec | None:
    """
    The spec the other finders give for ``fullname``, with its loader wrapped in :class:`RegisterAfterExec`.

    :return: the wrapped spec, or None (the import then goes on as if the hook were not there)
    """
    for finder in sys.meta_path:
        if getattr(finder, "sb3_latent_safe_zoo_hook", False):
            continue
        find = getattr(finder, "find_spec", None)
        spec = find(fullname, path, target) if find is not None else None
        if spec is not None:
            break
    else:
        return None
    if spec.loader is None or not hasattr(spec.loader, "exec_module"):
        return None
    spec.loader = RegisterAfterExec(spec.loader)
    return spec
