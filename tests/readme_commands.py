"""
The README's own commands, read from the README itself (no copy): the fenced ``bash`` block under a given heading,
or an inline code span that starts with a given command.

Used by ``tests/test_readme_commands.py`` (which runs them) and by ``.ci/run`` (which runs the set-up block in a fresh
virtual environment)::

    python tests/readme_commands.py "Set up (fresh machine)"     # prints that section's fenced block

Stdlib only: ``.ci/run`` calls it before anything is installed. A heading or command that is not found raises
:class:`ReadmeError` naming what was looked for and the headings there are, so a README change that moves or renames a
section fails loudly instead of silently testing nothing.
"""

from __future__ import annotations

import re
import shlex
import sys
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"
#: the headings whose fenced blocks CI and the tests run
SETUP = "Set up (fresh machine)"
MAIN_JOB = "Main job: a short training run"
ZOO_JOB = "Any algorithm on any scenario: the RL Zoo"
TESTS = "Tests"
EVALUATION = "Evaluation"

_HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")
_FENCE = re.compile(r"^(```|~~~)\s*([\w+-]*)\s*$")


class ReadmeError(LookupError):
    """A heading, block or command the tests rely on is missing from the README."""


def _lines(readme: Path | str | None) -> list[str]:
    path = Path(readme) if readme is not None else README
    return path.read_text(encoding="utf-8").splitlines()


def headings(readme: Path | str | None = None) -> list[str]:
    """Every heading of the README (outside fenced blocks), in order."""
    found, fenced = [], False
    for line in _lines(readme):
        if _FENCE.match(line.strip()):
            fenced = not fenced
        elif not fenced and (match := _HEADING.match(line)):
            found.append(match.group(2))
    return found


def section(heading: str, readme: Path | str | None = None) -> list[str]:
    """The lines under ``heading`` (exact text, any level) up to the next heading of the same or a higher level."""
    lines, start, level, fenced = _lines(readme), None, 0, False
    for number, line in enumerate(lines):
        if _FENCE.match(line.strip()):
            fenced = not fenced
            continue
        match = None if fenced else _HEADING.match(line)
        if match is None:
            continue
        if start is None and match.group(2) == heading:
            start, level = number + 1, len(match.group(1))
        elif start is not None and len(match.group(1)) <= level:
            return lines[start:number]
    if start is None:
        raise ReadmeError(f"README.md has no heading {heading!r}; its headings: {headings(readme)}")
    return lines[start:]


def fenced_blocks(heading: str, language: str = "bash", readme: Path | str | None = None) -> list[str]:
    """The fenced ``language`` blocks of the section under ``heading``, each as one string."""
    blocks: list[str] = []
    inside, keep, current = False, False, []
    for line in section(heading, readme):
        match = _FENCE.match(line.strip())
        if match and not inside:
            inside, keep, current = True, match.group(2) == language, []
        elif match and inside:
            if keep:
                blocks.append("\n".join(current))
            inside = False
        elif inside:
            current.append(line)
    if not blocks:
        raise ReadmeError(f"README.md section {heading!r} has no fenced ```{language} block")
    return blocks


def fenced_block(heading: str, language: str = "bash", readme: Path | str | None = None) -> str:
    """The only fenced ``language`` block under ``heading`` (an error if there are several)."""
    blocks = fenced_blocks(heading, language, readme)
    if len(blocks) != 1:
        raise ReadmeError(f"README.md section {heading!r} has {len(blocks)} fenced ```{language} blocks, expected one")
    return blocks[0]


def commands(block: str) -> list[list[str]]:
    """The commands of a shell block as argument lists: backslash continuations joined, comments and blanks dropped."""
    joined = re.sub(r"\\\n", " ", block)
    return [argv for line in joined.splitlines() if (argv := shlex.split(line, comments=True))]


def inline_command(prefix: str, readme: Path | str | None = None) -> list[str]:
    """The first inline code span of the README (outside fenced blocks) that starts with ``prefix``, as arguments."""
    fenced = False
    for line in _lines(readme):
        if _FENCE.match(line.strip()):
            fenced = not fenced
            continue
        if not fenced:
            for span in re.findall(r"`([^`]+)`", line):
                if span.startswith(prefix + " ") or span == prefix:
                    return shlex.split(span)
    raise ReadmeError(f"README.md has no inline code span starting with {prefix!r}")


def _is_flag(arg: str) -> bool:
    return re.match(r"-[A-Za-z-]", arg) is not None  # "-1" is a value, "-n" and "--seeds" are flags


def option_values(argv: list[str], flag: str) -> list[str]:
    """The values that follow ``flag`` in ``argv`` up to the next flag (empty where ``flag`` is absent)."""
    if flag not in argv:
        return []
    values = []
    for arg in argv[argv.index(flag) + 1 :]:
        if _is_flag(arg):
            break
        values.append(arg)
    return values


def with_option(argv: list[str], flag: str, *values: str) -> list[str]:
    """``argv`` with ``flag values`` in place of the flag and its current values, or appended where it is absent."""
    if flag not in argv:
        return [*argv, flag, *values]
    at = end = argv.index(flag)
    end += 1
    while end < len(argv) and not _is_flag(argv[end]):
        end += 1
    return [*argv[:at], flag, *values, *argv[end:]]


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(f"usage: python {sys.argv[0]} HEADING   (prints the README's fenced bash block under HEADING)")
    try:
        print(fenced_block(sys.argv[1]))
    except ReadmeError as error:
        sys.exit(f"{sys.argv[0]}: {error}")
