"""The ``python benchmarks/<script>.py ...`` command lines committed to the repository, and what they parse to.

Read by ``tests/test_benchmark_commands.py`` and ``tests/data/make_benchmark_command_args.py``. A command line is
taken from every committed text file (README.md, docs/, the result files under ``benchmarks/results/``, the
``*.commands.txt`` of the learning-curve runs, ...) and from the module docstrings of ``benchmarks/*.py``:

- an occurrence inside a markdown code span (an odd number of backticks before it on its line) ends at the closing
  backtick, any other at the end of its line, after joining shell continuation lines (``\\`` at the end of a line);
- the arguments are split like a POSIX shell does (``shlex``), and end at a comment (``#``), a redirection or control
  operator (``>``, ``|``, ``&``, ``;``) or a parenthesis (prose after the command, as in ``(partial: ...)``);
- a ``<placeholder>`` (e.g. ``<worktree of c1a7468>``) is one argument.

``python -m ...`` commands of the package are not benchmark scripts and are left out. A command is keyed by its
normal form, ``python benchmarks/<script>.py`` followed by ``shlex.join`` of its arguments.
"""

from __future__ import annotations

import ast
import dataclasses
import json
import os
import re
import shlex
import subprocess
from collections.abc import Iterator
from typing import Any

ROOT = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir))
DATA = os.path.join(ROOT, "tests", "data", "benchmark_command_args.json")
REGENERATE = "python tests/data/make_benchmark_command_args.py"

#: ``python benchmarks/<script>.py`` (not part of a longer word or path)
COMMAND = re.compile(r"(?<![\w/.-])python3? (?:\./)?benchmarks/(\w+)\.py(?![\w.])")
PLACEHOLDER = re.compile(r"<[^<>\s][^<>\n]*>")
CONTINUATION = re.compile(r"[ \t]*\\\n[ \t]*")
#: files that cannot hold a command line (or hold the stored commands themselves)
SKIPPED_SUFFIXES = (".csv", ".png", ".zip", ".npz", ".pt", ".pkl", ".gz")
SKIPPED_PATHS = {os.path.relpath(DATA, ROOT)}


def extract(text: str) -> Iterator[tuple[str, list[str]]]:
    """``(script, argv)`` of every benchmark command line in ``text``."""
    text = CONTINUATION.sub(" ", text)
    for match in COMMAND.finditer(text):
        line_start = text.rfind("\n", 0, match.start()) + 1
        closing = "`" if text.count("`", line_start, match.start()) % 2 else "\n"
        end = text.find(closing, match.end())
        segment = text[match.end() : end if end >= 0 else len(text)]
        segment = PLACEHOLDER.sub(lambda m: shlex.quote(m.group(0)), segment)
        lexer = shlex.shlex(segment, posix=True, punctuation_chars="();<>|&")
        lexer.whitespace_split = True
        argv = []
        for token in lexer:
            if token and set(token) <= set("();<>|&"):
                break
            argv.append(token)
        yield match.group(1), argv


def command_key(script: str, argv: list[str]) -> str:
    """The normal form of a command line: the key of the stored arguments."""
    return " ".join(["python", f"benchmarks/{script}.py", *map(shlex.quote, argv)])


def _scanned(path: str) -> bool:
    if path in SKIPPED_PATHS or path.endswith(SKIPPED_SUFFIXES):
        return False
    if path.endswith(".py"):
        return os.path.dirname(path) == "benchmarks"
    return True


def _text(path: str, raw: bytes) -> str | None:
    if b"\0" in raw[:8192]:
        return None
    text = raw.decode("utf-8", errors="replace")
    if path.endswith(".py"):
        try:
            return ast.get_docstring(ast.parse(text), clean=True) or ""
        except SyntaxError:
            return ""
    return text


def _git(*args: str, stdin: bytes | None = None) -> bytes:
    return subprocess.run(["git", "-C", ROOT, *args], input=stdin, capture_output=True, check=True).stdout


def committed_files() -> dict[str, bytes]:
    """Path -> content of every scanned file in git's ``HEAD`` (the working tree's files where git is unavailable)."""
    try:
        paths = [p for p in _git("ls-tree", "-r", "--name-only", "-z", "HEAD").decode().split("\0") if _scanned(p)]
    except (OSError, subprocess.CalledProcessError):
        return worktree_files()
    out = _git("cat-file", "--batch", stdin="".join(f"HEAD:{p}\n" for p in paths).encode())
    files, pos = {}, 0
    for path in paths:
        header_end = out.index(b"\n", pos)
        size = int(out[pos:header_end].split()[2])
        files[path] = out[header_end + 1 : header_end + 1 + size]
        pos = header_end + 1 + size + 1
    return files


def worktree_files() -> dict[str, bytes]:
    """Path -> content of every scanned file of the working tree (git's tracked and untracked, not ignored, files)."""
    try:
        listed = _git("ls-files", "-z", "--cached", "--others", "--exclude-standard").decode().split("\0")
    except (OSError, subprocess.CalledProcessError):
        listed = []
        for folder, dirs, names in os.walk(ROOT):
            dirs[:] = [d for d in dirs if not d.startswith((".", "checkpoints", "__pycache__", "build"))]
            listed += [os.path.relpath(os.path.join(folder, name), ROOT) for name in names]
    files = {}
    for path in listed:
        if path and _scanned(path) and os.path.isfile(os.path.join(ROOT, path)):
            with open(os.path.join(ROOT, path), "rb") as handle:
                files[path] = handle.read()
    return files


def collect(files: dict[str, bytes]) -> dict[str, dict[str, Any]]:
    """Command key -> ``{"script", "argv", "files"}`` of every command line in ``files``."""
    commands: dict[str, dict[str, Any]] = {}
    for path, raw in sorted(files.items()):
        text = _text(path, raw)
        if not text or "benchmarks/" not in text:
            continue
        for script, argv in extract(text):
            entry = commands.setdefault(command_key(script, argv), {"script": script, "argv": argv, "files": []})
            if path not in entry["files"]:
                entry["files"].append(path)
    return commands


def jsonable(value: Any, argv: list[str] = ()) -> Any:
    """``value`` with tuples as lists and paths inside the checkout (the scripts' defaults) relative to ``<repo>``: a
    JSON value that does not depend on where the checkout lies. A path written in the command line (``argv``) stays."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = dataclasses.asdict(value)
    if isinstance(value, dict):
        return {str(k): jsonable(v, argv) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v, argv) for v in value]
    inside = isinstance(value, str) and (value == ROOT or value.startswith(ROOT + os.sep))
    if inside and not any(value in arg for arg in argv):
        return "<repo>" + value[len(ROOT) :].replace(os.sep, "/")
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"not JSON-safe: {value!r}")


def load_stored() -> dict[str, Any]:
    with open(DATA) as handle:
        return json.load(handle)
