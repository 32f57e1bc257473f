"""The project's documents: every citation in the source tree resolves inside the repository.

* A docstring or comment that names a Markdown file (``something.md``) names a file of the
  repository, relative to its root; a section reference ``§anchor`` names a heading of the
  nearest Markdown file named before it (on its line or the two lines above), by the anchor a
  code host gives the heading (lower case, spaces as hyphens).
* docs/ is linked from the README; every ``##`` section of a document in docs/ ends with a
  "Verified by" paragraph, and every test it names (``tests/...py::test_name``) exists.
* Links between the documents (``[text](file.md#anchor)``) resolve.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs"
#: Where docstrings and comments live.
SOURCE_DIRS = ("core", "pilco_cli", "tests", "benchmarks", "examples", "configs")
SOURCE_SUFFIXES = (".py", ".toml", ".xml")

SECTION = "\u00a7"
MD_FILE = re.compile(r"(?<![\w./-])([\w./-]*[\w-]\.md)\b")
SECTION_REF = re.compile(SECTION + r"([\w-]*)")
TEST_REF = re.compile(r"`(tests/[\w/]+\.py)::(\w+)`")
LINK = re.compile(r"\]\(([\w./-]*\.md)?(?:#([\w-]+))?\)")


def slug(heading: str) -> str:
    """The anchor a code host gives a Markdown heading: lower case, punctuation dropped,
    spaces as hyphens (GitHub's rule, enough for the plain headings of docs/)."""
    text = heading.strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(md: Path) -> set[str]:
    """The anchors of every heading of a Markdown file (outside code blocks)."""
    out, fenced = set(), False
    for line in md.read_text(encoding="utf-8").splitlines():
        if line.startswith("```"):
            fenced = not fenced
        elif not fenced and re.match(r"#{1,6} ", line):
            out.add(slug(line.lstrip("#")))
    return out


def source_files() -> list[Path]:
    """Every source file of :data:`SOURCE_DIRS`, except this one (its strings are examples)."""
    files = []
    for d in SOURCE_DIRS:
        files += [p for p in sorted((REPO / d).rglob("*")) if p.suffix in SOURCE_SUFFIXES]
    return [p for p in files if p != Path(__file__).resolve()]


def citations(path: Path) -> list[tuple[int, str, str | None]]:
    """(line number, cited file, cited anchor or None) of every citation in ``path``.

    A section reference without a Markdown file on its line or the two lines above is
    returned with the file ``""``.
    """
    lines = path.read_text(encoding="utf-8").splitlines()
    out = []
    for i, line in enumerate(lines):
        files_here = [(m.start(), m.group(1)) for m in MD_FILE.finditer(line)]
        out += [(i + 1, f, None) for _, f in files_here]
        for m in SECTION_REF.finditer(line):
            before = [f for pos, f in files_here if pos < m.start()]
            if not before:
                for prev in reversed(lines[max(0, i - 2) : i]):
                    before = [mm.group(1) for mm in MD_FILE.finditer(prev)]
                    if before:
                        break
            out.append((i + 1, before[-1] if before else "", m.group(1)))
    return out


def test_every_cited_document_and_section_is_in_the_repository():
    problems = []
    cache: dict[Path, set[str]] = {}
    n = 0
    for path in source_files():
        for line, name, anchor in citations(path):
            n += 1
            where = f"{path.relative_to(REPO)}:{line}"
            if not name:
                problems.append(f"{where}: {SECTION}{anchor} names no document before it")
                continue
            target = REPO / name
            if not target.is_file():
                problems.append(f"{where}: {name} is not a file of the repository")
                continue
            if anchor is not None and target.suffix == ".md":
                found = cache.setdefault(target, anchors(target))
                if anchor not in found:
                    problems.append(f"{where}: {name} has no heading {SECTION}{anchor}")
    assert not problems, "\n".join(problems)
    assert n > 20  # the source does cite the documents


def test_the_citation_scanner_finds_bad_citations(tmp_path):
    """The scanner sees a missing file, a missing section and a section without a file."""
    f = tmp_path / "x.py"
    f.write_text(
        '"""See docs/maths.md §moment-matching and NOPE.md §1.\n\n\n§orphan"""\n',
        encoding="utf-8",
    )
    assert citations(f) == [
        (1, "docs/maths.md", None),
        (1, "NOPE.md", None),
        (1, "docs/maths.md", "moment-matching"),
        (1, "NOPE.md", "1"),
        (4, "", "orphan"),
    ]
    assert "moment-matching" in anchors(DOCS / "maths.md")
    assert slug(" Output-variance jitter") == "output-variance-jitter"


def test_docs_are_linked_from_the_readme():
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    docs = sorted(p.name for p in DOCS.glob("*.md"))
    assert docs == ["design.md", "maths.md", "parity.md"]
    for name in docs:
        assert f"(docs/{name})" in readme, name


def _sections(md: Path) -> list[tuple[str, str]]:
    """(heading, body) of every ``##`` section of a Markdown file."""
    parts = re.split(r"^## (.+)$", md.read_text(encoding="utf-8"), flags=re.M)
    return list(zip(parts[1::2], parts[2::2], strict=True))


def _test_names(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    return {n.name for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)}


@pytest.mark.parametrize("name", ["maths.md", "design.md", "parity.md"])
def test_every_section_names_tests_that_exist(name):
    md = DOCS / name
    sections = _sections(md)
    assert sections, name
    problems = []
    for heading, body in sections:
        verified = body.split("**Verified by:**")
        if len(verified) != 2:
            problems.append(f"{name} § {heading}: no (or more than one) 'Verified by' paragraph")
            continue
        refs = TEST_REF.findall(verified[1])
        if not refs:
            problems.append(f"{name} § {heading}: 'Verified by' names no test")
        for file, test in refs:
            path = REPO / file
            if not path.is_file():
                problems.append(f"{name} § {heading}: {file} does not exist")
            elif test not in _test_names(path):
                problems.append(f"{name} § {heading}: {file} has no {test}")
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize("name", ["maths.md", "design.md", "parity.md"])
def test_links_between_documents_resolve(name):
    md = DOCS / name
    problems = []
    for target, anchor in LINK.findall(md.read_text(encoding="utf-8")):
        path = (md.parent / target).resolve() if target else md
        if not path.is_file():
            problems.append(f"{name}: link to {target} which does not exist")
        elif anchor and anchor not in anchors(path):
            problems.append(f"{name}: {target or name} has no heading #{anchor}")
    assert not problems, "\n".join(problems)


def test_core_never_imports_pilco_cli():
    """The layering docs/design.md describes: core/ knows nothing of the command line."""
    bad = []
    for path in sorted((REPO / "core").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            bad += [f"{path.relative_to(REPO)}: {n}" for n in names if n.startswith("pilco_cli")]
    assert not bad, bad
