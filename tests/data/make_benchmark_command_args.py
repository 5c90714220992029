"""Write ``tests/data/benchmark_command_args.json``: the arguments every committed benchmark command line parses to.

    python tests/data/make_benchmark_command_args.py

Collects the ``python benchmarks/<script>.py ...`` command lines of the committed files and of the working tree
(``tests/benchmark_commands.py`` says where and how), parses each with its script's argument parser (parsing only:
nothing runs) and stores ``{command: {"script": ..., "args": dataclasses.asdict(Args)}}`` (JSON-safe: tuples as
lists, paths inside the checkout as ``<repo>/...``). A command line its script refuses is stored with ``"error"``
(the parser's message) instead of ``"args"``. ``tests/test_benchmark_commands.py`` checks that every committed
command line is stored and still parses to the stored arguments; run this again after committing new ones.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
from typing import Any

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir))
import benchmark_commands  # noqa: E402  (tests/benchmark_commands.py)
import benchmark_scripts  # noqa: E402  (tests/benchmark_scripts.py)

_MODULES: dict[str, Any] = {}


class _Parsed(Exception):
    def __init__(self, namespace: argparse.Namespace):
        self.namespace = namespace


def _module(script: str):
    if script not in _MODULES:
        _MODULES[script] = benchmark_scripts.load(script)
    return _MODULES[script]


def _parse_argparse(script: str, argv: list[str]) -> Any:
    """The ``Args`` of ``argv`` with the scripts' argparse parsers (before tyro): ``parse_args`` where the script has
    one, else the namespace of the parser that ``main`` builds (intercepted: ``main`` stops there)."""
    module = _module(script)
    saved_argv, saved_parse = sys.argv, argparse.ArgumentParser.parse_args
    sys.argv = [f"benchmarks/{script}.py", *argv]
    try:
        if hasattr(module, "parse_args"):
            return module.parse_args()

        def intercept(self, args=None, namespace=None):
            raise _Parsed(saved_parse(self, args, namespace))

        argparse.ArgumentParser.parse_args = intercept
        try:
            module.main()
        except _Parsed as parsed:
            values = vars(parsed.namespace)
            return module.Args(**values) if hasattr(module, "Args") else values
        raise AssertionError(f"{script}.main() did not parse its arguments")
    finally:
        sys.argv, argparse.ArgumentParser.parse_args = saved_argv, saved_parse


def parse(script: str, argv: list[str]) -> dict[str, Any]:
    """``{"args": ...}`` (JSON-safe) or ``{"error": <the parser's message>}``."""
    stderr = io.StringIO()
    try:
        with contextlib.redirect_stderr(stderr):
            args = _parse_argparse(script, argv)
    except SystemExit:
        return {"error": stderr.getvalue().strip().splitlines()[-1]}
    return {"args": benchmark_commands.jsonable(args)}


def main() -> None:
    commands = benchmark_commands.collect(benchmark_commands.committed_files())
    for key, entry in benchmark_commands.collect(benchmark_commands.worktree_files()).items():
        commands.setdefault(key, entry)
    stored = {key: {"script": entry["script"], **parse(entry["script"], entry["argv"])} for key, entry in commands.items()}
    stored = dict(sorted(stored.items()))
    with open(benchmark_commands.DATA, "w") as handle:  # one line per command line
        handle.write("{\n" + ",\n".join(f"{json.dumps(k)}: {json.dumps(v)}" for k, v in stored.items()) + "\n}\n")
    errors = [key for key, value in stored.items() if "error" in value]
    print(f"{len(stored)} command lines -> {os.path.relpath(benchmark_commands.DATA)} ({len(errors)} refused)")
    for key in errors:
        print(f"  refused: {key[:120]}: {stored[key]['error']}")


if __name__ == "__main__":
    main()
