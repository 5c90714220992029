"""
Fresh-venv installs: a regular and an editable install each put the zoo hook in place, uninstall removes it, and the
hook imports nothing at start-up. What it costs in start-up time is measured by ``benchmarks/zoo_hook_startup.py``
(a benchmark, not a timed test: these machines are shared), with the ``Venv`` and ``copy_source`` of this file.

The venvs reuse the dependencies already installed (torch, rl_zoo3, ...) through a ``.pth`` that names this
interpreter's site-packages: a plain path line, so the ``.pth`` files there (our own hook, the project's editable
install) are not run in the venv. pip installs with ``--no-deps --no-build-isolation``: no network needed. The
package is built from a copy of the source tree, so the working tree gets no ``build/`` leftovers.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from sb3_latent_safe._build import PTH_NAME
from sb3_latent_safe.zoo._finder import DISABLE_VARIABLE

REPO = Path(__file__).resolve().parents[1]
SOURCES = ["setup.cfg", "pyproject.toml", "README.md", "MANIFEST.in", "sb3_latent_safe", "zoo_hyperparams"]
STARTUP = (
    "import sys; m = sorted(sys.modules); p = [getattr(f, '__name__', type(f).__name__) for f in sys.meta_path]; "
    "import json; print(json.dumps([m, p]))"
)
#: in the venv: are our algorithms in the zoo, and which YAML does the zoo read for latent_swppo (no --conf-file)?
ZOO_PROBE = (
    "import argparse, json, rl_zoo3; from rl_zoo3.exp_manager import ExperimentManager; "
    "m = ExperimentManager(argparse.Namespace(), 'latent_swppo', 'SafeBEV-Highway-v0', 'logs'); "
    "print(json.dumps([sorted(set(rl_zoo3.ALGOS) & {'latent_swppo', 'latent_ppo'}), m.config]))"
)


class Venv:
    def __init__(self, root: Path):
        subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(root)], check=True, timeout=120)
        self.python = str(root / "bin" / "python")
        self.purelib = Path(self.run("import sysconfig; print(sysconfig.get_path('purelib'))").strip())
        # The dependencies, without running the .pth files that sit beside them.
        (self.purelib / "_deps.pth").write_text(sysconfig.get_path("purelib") + "\n")

    def run(self, code: str, env: dict[str, str] | None = None) -> str:
        result = subprocess.run(
            [self.python, "-c", code], capture_output=True, text=True, timeout=300, cwd="/", env={**os.environ, **(env or {})}
        )
        assert result.returncode == 0, result.stderr[-3000:]
        return result.stdout

    def pip(self, *args: str) -> None:
        result = subprocess.run(
            [sys.executable, "-m", "pip", "--python", self.python, *args], capture_output=True, text=True, timeout=600
        )
        assert result.returncode == 0, f"pip {' '.join(args)} failed:\n{result.stdout[-3000:]}{result.stderr[-3000:]}"

    def install(self, source: Path, editable: bool) -> None:
        self.pip("install", "--no-deps", "--no-build-isolation", "--no-index", *(["-e"] if editable else []), str(source))

    def startup(self, env: dict[str, str] | None = None) -> tuple[list[str], list[str]]:
        modules, finders = json.loads(self.run(STARTUP, env))
        return modules, finders

    def record(self) -> str:
        (dist_info,) = self.purelib.glob("sb3_latent_safe-*.dist-info")
        return (dist_info / "RECORD").read_text()


def copy_source(target: Path) -> Path:
    """A copy, at ``target``, of what a build needs (no build/ or egg-info of the working tree)."""
    for name in SOURCES:
        path = REPO / name
        if path.is_dir():
            shutil.copytree(path, target / name, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
        else:
            target.mkdir(exist_ok=True)
            shutil.copy2(path, target / name)
    return target


@pytest.fixture
def source(tmp_path) -> Path:
    return copy_source(tmp_path / "src")


def check_installed(venv: Venv, baseline: tuple[list[str], list[str]], yaml_folder: Path) -> None:
    hook = venv.purelib / PTH_NAME
    assert hook.is_file(), f"{PTH_NAME} is not in the venv's site-packages"
    assert hook.read_text().count("\n") == 1 and hook.read_text().startswith("import sys, marshal; exec(")
    assert f"{PTH_NAME}," in venv.record(), "the .pth is not in RECORD: pip uninstall would leave it behind"
    modules, finders = venv.startup()
    assert modules == baseline[0], f"start-up imports changed: {sorted(set(modules) ^ set(baseline[0]))}"
    assert "torch" not in modules
    assert finders == ["ZooHookFinder", *baseline[1]]
    algos, config = json.loads(venv.run(ZOO_PROBE))
    assert algos == ["latent_ppo", "latent_swppo"]
    assert Path(config) == yaml_folder / "latent_swppo.yml" and Path(config).is_file()


def check_uninstalled(venv: Venv, baseline: tuple[list[str], list[str]]) -> None:
    venv.pip("uninstall", "-y", "sb3-latent-safe")
    assert not (venv.purelib / PTH_NAME).exists(), "pip uninstall left the zoo hook behind"
    assert venv.startup() == baseline


def test_regular_install_hook_package_data_and_uninstall(tmp_path, source):
    venv = Venv(tmp_path / "venv")
    baseline = venv.startup()
    venv.install(source, editable=False)
    packaged = venv.purelib / "sb3_latent_safe" / "zoo" / "hyperparams"
    assert sorted(p.name for p in packaged.glob("*.yml")) == sorted(p.name for p in (REPO / "zoo_hyperparams").glob("*.yml"))
    assert not (venv.purelib / "zoo_hyperparams").exists()
    check_installed(venv, baseline, packaged)
    check_uninstalled(venv, baseline)


@pytest.mark.slow
def test_editable_install_hook_and_uninstall(tmp_path, source):
    venv = Venv(tmp_path / "venv")
    baseline = venv.startup()
    venv.install(source, editable=True)
    assert not (source / "sb3_latent_safe" / "zoo" / "hyperparams").exists()
    # setuptools' own editable finder imports modules at start-up: compare with the hook turned off instead
    editable_only = venv.startup(env={DISABLE_VARIABLE: "1"})
    assert editable_only[1] == [*baseline[1], "_EditableFinder"], editable_only[1]
    check_installed(venv, editable_only, source / "zoo_hyperparams")  # the source tree's YAMLs: edits apply at once
    check_uninstalled(venv, baseline)
