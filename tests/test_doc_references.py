"""Every reference in code and docs resolves: linked and named files exist, DESIGN.md sections exist.

The manual must stand on its own: a page, a source file or a "DESIGN.md §n" cited anywhere in the
repository has to be in the repository.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = [
    p
    for pattern in ("*.md", "docs/*.md", "examples/**/*", "redpar_hil/**/*", "firmware_model/**/*", "tools/*")
    for p in ROOT.glob(pattern)
    if p.suffix in (".md", ".py", ".toml") and p.is_file()
] + [p for p in (ROOT / "tests").glob("*.py") if p.name != Path(__file__).name]

LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")  # Markdown link target, anchor dropped
# a repository path: starts in a top-level folder and ends in a file suffix
REPO_PATH = re.compile(
    r"(?<![\w/.-])((?:docs|dbc|redpar_hil|firmware_model|tools|tests|benchmarks|examples|requirements)"
    r"/[\w./-]*\.(?:md|py|toml|dbc|txt|png|json))\b"
)
PAGE = re.compile(r"(?<![\w/.-])([A-Z][A-Z_]+\.md)\b")  # a page named bare: CONFIG.md
PLACEHOLDERS = {"FILE.md"}  # metavars of the command line, not pages
DESIGN_SECTION = re.compile(r"DESIGN(?:\.md)?\s*(§\s*\d(?:\s*(?:/|,|and|…|\.\.\.)\s*§?\s*\d)*)")


def _design_sections() -> set[str]:
    text = (ROOT / "docs" / "DESIGN.md").read_text()
    return set(re.findall(r"^## §(\d)", text, flags=re.M))


def _texts() -> list[tuple[Path, str]]:
    return [(p, p.read_text(encoding="utf-8")) for p in SOURCES]


def test_the_scan_sees_the_repository() -> None:
    names = {p.relative_to(ROOT).as_posix() for p in SOURCES}
    assert {"README.md", "docs/ARCHITECTURE.md", "firmware_model/laws/gpc.py"} <= names


def test_design_has_sections_1_to_7() -> None:
    assert _design_sections() == {str(i) for i in range(1, 8)}


def test_design_references_resolve() -> None:
    have = _design_sections()
    missing = []
    for path, text in _texts():
        for m in DESIGN_SECTION.finditer(text):
            for n in re.findall(r"\d", m.group(1)):
                if n not in have:
                    missing.append(f"{path.relative_to(ROOT)}: {m.group(0)}")
    assert not missing, missing


@pytest.mark.parametrize("kind", ["link", "path", "page"])
def test_file_references_resolve(kind: str) -> None:
    missing = []
    for path, text in _texts():
        if kind == "link" and path.suffix == ".md":
            for target in LINK.findall(text):
                if "://" in target or target.startswith("mailto:"):
                    continue
                if not (path.parent / target).exists():
                    missing.append(f"{path.relative_to(ROOT)}: ({target})")
        elif kind == "path":
            for target in REPO_PATH.findall(text):
                if not (ROOT / target).exists() and not (path.parent / target).exists():
                    missing.append(f"{path.relative_to(ROOT)}: {target}")
        elif kind == "page":
            for name in PAGE.findall(text):
                if name in PLACEHOLDERS:
                    continue
                if not any((d / name).exists() for d in (ROOT, ROOT / "docs", path.parent)):
                    missing.append(f"{path.relative_to(ROOT)}: {name}")
    assert not missing, missing


def test_the_checks_catch_a_dangling_reference(tmp_path: Path) -> None:
    """The patterns find what they are meant to (a check that matches nothing would always pass)."""
    text = "see [x](docs/NOPE.md), `redpar_hil/nope.py`, DESIGN.md §9, NOPE.md and DESIGN §2/§4"
    assert LINK.findall(text) == ["docs/NOPE.md"]
    assert "redpar_hil/nope.py" in REPO_PATH.findall(text)
    assert "NOPE.md" in PAGE.findall(text)
    found = [re.findall(r"\d", m.group(1)) for m in DESIGN_SECTION.finditer(text)]
    assert found == [["9"], ["2", "4"]]
