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


def _module(script: str):
    if script not in _MODULES:
        _MODULES[script] = benchmark_scripts.load(script)
    return _MODULES[script]


def parse(script: str, argv: list[str]) -> dict[str, Any]:
    """``{"args": ...}`` (JSON-safe) or ``{"error": <the parser's message>}``."""
    stderr = io.StringIO()
    try:
        with contextlib.redirect_stderr(stderr):
            args = _module(script).parse_args(argv)
    except SystemExit:
        return {"error": stderr.getvalue().strip().splitlines()[-1]}
    return {"args": benchmark_commands.jsonable(args, argv)}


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
