"""Import a script of ``benchmarks/`` (not a package) as a module, for the tests of its pure functions."""

import importlib.util
import os
import sys
from types import ModuleType

BENCHMARKS = os.path.join(os.path.dirname(__file__), os.pardir, "benchmarks")


def load(name: str) -> ModuleType:
    """``benchmarks/<name>.py`` as the module ``name`` (registered first: dataclasses look their module up)."""
    spec = importlib.util.spec_from_file_location(name, os.path.join(BENCHMARKS, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module
