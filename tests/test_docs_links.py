"""Relative links (files and #anchors) in the user-facing doc pages resolve."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs"
PAGES = ["index.md", "user-guide.md", "formats.md", "benchmarks.md", "cli.md", "official.md", "serve.md"]


def anchors(markdown: str) -> set[str]:
    """GitHub-style heading anchors plus explicit <a id="..."> targets."""
    found = set(re.findall(r'<a id="([^"]+)"', markdown))
    for heading in re.findall(r"^#+\s+(.*)$", markdown, flags=re.MULTILINE):
        text = re.sub(r'<a id="[^"]+"></a>', "", heading).strip().lower()
        found.add(re.sub(r"[^\w\- ]", "", text).replace(" ", "-"))
    return found


@pytest.mark.parametrize("page", PAGES)
def test_links_resolve(page: str) -> None:
    source = DOCS / page
    text = source.read_text(encoding="utf-8")
    problems = []
    for link in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"^[a-z]+://", link):
            continue
        path, _, anchor = link.partition("#")
        target = (source.parent / path).resolve() if path else source
        if not target.exists():
            problems.append(f"{link}: no such file")
        elif anchor and target.suffix == ".md" and anchor not in anchors(target.read_text(encoding="utf-8")):
            problems.append(f"{link}: no heading #{anchor} in {target.name}")
    assert not problems, f"{page}: " + "; ".join(problems)
