"""Citations of the design document: every "docs/design.md section N" names a section that exists there, and
nothing cites a design file outside the repository (the first brief, ``../shared``, a bare DESIGN.md)."""

import pathlib
import re
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
DESIGN = ROOT / "docs" / "design.md"
TEXT_SUFFIXES = {".py", ".md", ".yml", ".yaml", ".txt", ".cfg", ".toml", ".in", ".rst", ".ini", ".sh"}

#: "docs/design.md section 5", "docs/design.md section 4's ...", "docs/design.md sections 3 and 4" (across line breaks)
CITATION = re.compile(r"docs/design\.md(?:'s)?\s+sections?\s+(\d+(?:\s*(?:,|and|-)\s*\d+)*)")
#: references to a design document that is not docs/design.md: the first brief and anything in the folder beside the repo
OUTSIDE = (
    re.compile(r"\bDESIGN(?:\.md)?\b"),  # the first brief's name (docs/design.md is lower case)
    re.compile(r"\.\./shared\b"),
    re.compile(r"(?<![\w/])shared/(?:DESIGN|STYLE|README)", re.IGNORECASE),
)
BARE_DESIGN = re.compile(r"(?<![\w/.-])design\.md")  # lower case, not preceded by docs/ (DESIGN.md: OUTSIDE)


def design_sections(text: str) -> set[int]:
    """The numbers of the ``## N. Title`` headings."""
    return {int(number) for number in re.findall(r"^## (\d+)\. ", text, flags=re.MULTILINE)}


def problems(text: str, sections: set[int], in_docs: bool = False) -> list[str]:
    """
    What is wrong with the design citations of one file's text.

    :param text: the file's text
    :param sections: the section numbers that docs/design.md has
    :param in_docs: the file lies in docs/, where a relative ``design.md`` link is docs/design.md
    :return: one message per bad citation, with its line number
    """

    def line(position: int) -> int:
        return text.count("\n", 0, position) + 1

    found = []
    for match in CITATION.finditer(text):
        for number in map(int, re.findall(r"\d+", match.group(1))):
            if number not in sections:
                found.append(f"line {line(match.start())}: cites docs/design.md section {number}, which does not exist")
    for pattern in OUTSIDE:
        for match in pattern.finditer(text):
            found.append(f"line {line(match.start())}: cites {match.group(0)!r}, a file outside the repository")
    if not in_docs:
        for match in BARE_DESIGN.finditer(text):
            found.append(f"line {line(match.start())}: cites {match.group(0)!r} without docs/ (name docs/design.md)")
    return found


def repository_text_files() -> list[pathlib.Path]:
    """Tracked files and new ones that git does not ignore (so a citation is caught before its first commit)."""
    listed = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.splitlines()
    files = [ROOT / name for name in listed if pathlib.Path(name).suffix in TEXT_SUFFIXES]
    return [path for path in files if path.is_file() and path.resolve() != pathlib.Path(__file__).resolve()]


def test_design_document_numbers_its_sections_in_order():
    numbers = re.findall(r"^## (\d+)\. ", DESIGN.read_text(encoding="utf-8"), flags=re.MULTILINE)
    assert [int(n) for n in numbers] == list(range(1, len(numbers) + 1)), numbers


def test_every_design_citation_lands_on_a_section_and_none_leaves_the_repository():
    sections = design_sections(DESIGN.read_text(encoding="utf-8"))
    files = repository_text_files()
    assert len(files) > 50  # the listing worked
    bad = {}
    for path in files:
        relative = path.relative_to(ROOT)
        found = problems(path.read_text(encoding="utf-8", errors="replace"), sections, relative.parts[0] == "docs")
        if found:
            bad[str(relative)] = found
    assert not bad, bad


def test_the_code_cites_the_design_document():
    # the sections the docstrings rely on: if a rename dropped the citations, the test above would pass on nothing
    cited = set()
    for path in repository_text_files():
        for match in CITATION.finditer(path.read_text(encoding="utf-8", errors="replace")):
            cited |= {int(n) for n in re.findall(r"\d+", match.group(1))}
    assert {3, 4, 5, 7, 9} <= cited, cited


@pytest.mark.parametrize(
    "text, expected",
    [
        ("see docs/design.md section 3", []),
        ("see docs/design.md section 4's row convention", []),
        ("docs/design.md\n    section 5, step 3", []),
        ("docs/design.md sections 3 and 4", []),
        ("see docs/design.md section 42", ["section 42, which does not exist"]),
        ("docs/design.md sections 3 and 11", ["section 11, which does not exist"]),
        ("(DESIGN section 5)", ["'DESIGN', a file outside"]),
        ("DESIGN.md's contract", ["'DESIGN.md', a file outside"]),
        ("read ../shared/notes.txt", ["'../shared', a file outside"]),
        ("see design.md section 3", ["without docs/"]),
    ],
)
def test_the_checker_flags_what_it_should(text, expected):
    found = problems(text, sections={1, 2, 3, 4, 5})
    assert len(found) == len(expected), found
    for message, part in zip(found, expected, strict=True):
        assert part in message, (message, part)


def test_a_relative_link_inside_docs_is_allowed():
    assert problems("[the design](design.md)", {1}, in_docs=True) == []
    assert problems("[the design](design.md)", {1}, in_docs=False) != []
