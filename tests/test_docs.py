"""The documentation stays in step with the code: the shard schema table, the README's length, links."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from shards.schema import schema_markdown

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
BEGIN, END = "<!-- schema:begin -->", "<!-- schema:end -->"
README_MAX_LINES = 220

# [text](target) and ![alt](target); the target ends at whitespace or ")" (an optional title follows).
_LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
# A page written elsewhere, which may not exist yet; its links are checked once it does.
_PENDING = {"docs/cli.md", "cli.md"}


def _pages() -> list[Path]:
    return [ROOT / "README.md", *sorted(DOCS.glob("*.md"))]


def _without_code(text: str) -> str:
    """The text with fenced code blocks and inline code removed (they hold no links)."""
    text = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)
    return re.sub(r"`[^`\n]*`", "", text)


def test_shards_doc_holds_the_generated_schema():
    text = (DOCS / "shards.md").read_text(encoding="utf-8")
    assert text.count(BEGIN) == 1 and text.count(END) == 1, f"docs/shards.md needs one {BEGIN} and one {END}"
    between = text.split(BEGIN, 1)[1].split(END, 1)[0]
    assert between.strip("\n") == schema_markdown().strip("\n"), (
        "docs/shards.md's schema tables differ from shards.schema.schema_markdown(); replace the lines "
        f"between {BEGIN} and {END} by the output of\n"
        "  python -c \"from shards.schema import schema_markdown; print(schema_markdown(), end='')\"")


def test_readme_is_short():
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= README_MAX_LINES, (
        f"README.md has {len(lines)} lines (at most {README_MAX_LINES}): move detail into a docs/ page")


@pytest.mark.parametrize("page", _pages(), ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_point_to_files(page: Path):
    broken = []
    for target in _LINK.findall(_without_code(page.read_text(encoding="utf-8"))):
        if target.startswith(("http://", "https://", "mailto:", "#")):
            continue
        if target in _PENDING:
            continue
        path = target.split("#", 1)[0]
        if not (page.parent / path).exists():
            broken.append(target)
    assert not broken, f"{page.relative_to(ROOT)} links to missing files: {broken}"
