"""
setuptools commands that install the RL Zoo start-up hook (``setup.cfg``: ``[options] cmdclass``).

setuptools cannot declare a file at the root of a wheel, and a ``.pth`` file only runs from there
(a site directory). So:

- :class:`BuildPy` (regular wheels, ``pip install .``) writes ``sb3_latent_safe_zoo.pth`` into
  ``build_lib`` and lists it in ``get_outputs()``; it also copies the top-level ``zoo_hyperparams/*.yml``
  into the package as ``sb3_latent_safe/zoo/hyperparams/`` (a top-level folder is not in a wheel);
- :class:`EditableWheel` (``pip install -e .``) adds the same ``.pth`` to the editable wheel. Its hook point,
  ``editable_wheel._select_strategy``, is private setuptools API (checked with setuptools 84.2.1); if it is
  missing the build stops with an error instead of installing without the hook.

``pip uninstall`` removes the ``.pth`` in both cases: it is in the wheel's RECORD.

setuptools loads this file by path, without importing ``sb3_latent_safe`` (whose ``__init__`` needs torch):
keep it to the standard library and setuptools.
"""

from __future__ import annotations

import ast
import marshal
import os
import sys
from pathlib import Path

from setuptools.command.build_py import build_py as _build_py
from setuptools.command.editable_wheel import editable_wheel as _editable_wheel

PTH_NAME = "sb3_latent_safe_zoo.pth"
_PACKAGE_DIR = Path(__file__).resolve().parent
_FINDER_SOURCE = _PACKAGE_DIR / "zoo" / "_finder.py"
_HYPERPARAMS_SOURCE = _PACKAGE_DIR.parent / "zoo_hyperparams"
_HYPERPARAMS_TARGET = ("sb3_latent_safe", "zoo", "hyperparams")


def finder_code() -> str:
    """``zoo/_finder.py`` without its docstrings and comments: it is compiled at every start-up, so less is faster."""
    tree = ast.parse(_FINDER_SOURCE.read_text(encoding="utf-8"), str(_FINDER_SOURCE))  # a syntax error fails the build
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef)) and body:
            first = body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str):
                node.body = body[1:] or [ast.Pass()]
    return ast.unparse(tree)


def pth_line() -> str:
    """
    The one line of the ``.pth`` file: run :func:`finder_code` in a fresh namespace.

    ``site`` executes a ``.pth`` line that starts with ``import``; ``sys`` and ``marshal`` are loaded at start-up
    anyway, so the line adds nothing to ``sys.modules``. The code is embedded (not imported) because importing any
    module of ``sb3_latent_safe`` would import the package, torch included. It is embedded twice: compiled by the
    building interpreter (``marshal``, no compiling at start-up: about half the cost, measured), and as source for an
    interpreter with another bytecode (a pure wheel can be installed into another Python version).
    """
    code = finder_code()
    compiled = marshal.dumps(compile(code, PTH_NAME, "exec"))
    tag = sys.implementation.cache_tag
    return (
        f"import sys, marshal; exec(marshal.loads({compiled!r}) if sys.implementation.cache_tag == {tag!r} else {code!r}, "
        "{'__name__': 'sb3_latent_safe_zoo_hook'})\n"
    )


class BuildPy(_build_py):
    """``build_py`` that also writes the zoo ``.pth`` and ships ``zoo_hyperparams/*.yml`` as package data."""

    def run(self) -> None:
        super().run()
        if self.editable_mode:
            # The editable wheel gets the .pth from EditableWheel; the YAMLs are read from the source tree.
            return
        self._write_pth()
        self._copy_hyperparams()

    def _pth_path(self) -> str:
        return os.path.join(self.build_lib, PTH_NAME)

    def _hyperparams_files(self) -> list[tuple[Path, str]]:
        target = os.path.join(self.build_lib, *_HYPERPARAMS_TARGET)
        return [(path, os.path.join(target, path.name)) for path in sorted(_HYPERPARAMS_SOURCE.glob("*.yml"))]

    def _write_pth(self) -> None:
        os.makedirs(self.build_lib, exist_ok=True)
        with open(self._pth_path(), "w", encoding="utf-8") as file:
            file.write(pth_line())

    def _copy_hyperparams(self) -> None:
        files = self._hyperparams_files()
        if not files:
            raise RuntimeError(f"no zoo hyperparameter files found in {_HYPERPARAMS_SOURCE}: the wheel would lack them")
        for source, target in files:
            self.mkpath(os.path.dirname(target))
            self.copy_file(str(source), target)

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        outputs = list(super().get_outputs(include_bytecode))
        if not self.editable_mode:
            outputs.append(self._pth_path())
            outputs += [target for _, target in self._hyperparams_files()]
        return outputs


class _StrategyWithPth:
    """Wraps setuptools' editable strategy: the same wheel, plus the zoo ``.pth`` at its root."""

    def __init__(self, strategy):
        self.strategy = strategy

    def __enter__(self):
        self.strategy.__enter__()
        return self

    def __exit__(self, *exc_info):
        return self.strategy.__exit__(*exc_info)

    def __call__(self, wheel, files, mapping):
        self.strategy(wheel, files, mapping)
        wheel.writestr(PTH_NAME, pth_line().encode("utf-8"))


class EditableWheel(_editable_wheel):
    """``editable_wheel`` whose wheel also holds the zoo ``.pth``."""

    def run(self) -> None:
        if not callable(getattr(_editable_wheel, "_select_strategy", None)):
            import setuptools

            raise RuntimeError(
                f"setuptools {setuptools.__version__} has no editable_wheel._select_strategy, where sb3-latent-safe adds "
                f"its RL Zoo hook ({PTH_NAME}) to editable installs. Pin a setuptools that has it "
                "(84.2.1 does) in the build environment, or use a regular install (pip install .)."
            )
        super().run()

    def _select_strategy(self, name, tag, build_lib):  # type: ignore[override]
        return _StrategyWithPth(super()._select_strategy(name, tag, build_lib))
