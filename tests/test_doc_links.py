"""The documentation's links hold: every relative link of the README, docs/ and benchmarks/README.md names a
file of the repository and, with an anchor, one of its headings (GitHub's heading ids)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from tests import ROOT

LINK = re.compile(r"\]\(([^)\s]+)\)")


def heading_ids(text: str) -> set[str]:
    """The ids GitHub gives a page's headings: lower case, punctuation dropped, spaces as hyphens, a repeat
    numbered (``-1``, ``-2``); code fences are not headings."""
    ids, seen = set(), {}
    text = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)
    for m in re.finditer(r"^#{1,6}\s+(.*?)\s*#*\s*$", text, flags=re.M):
        base = re.sub(r"[^\w\- ]", "", m.group(1).strip().lower()).replace(" ", "-")
        n = seen.get(base, 0)
        seen[base] = n + 1
        ids.add(base if n == 0 else f"{base}-{n}")
    return ids


def broken_links(root: Path, pages: list[Path]) -> list[str]:
    out = []
    for page in pages:
        text = page.read_text()
        for m in LINK.finditer(re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)):
            target = m.group(1)
            if re.match(r"[a-z]+:", target):  # https:, mailto:
                continue
            path, _, anchor = target.partition("#")
            dest = (page.parent / path).resolve() if path else page
            if not dest.exists():
                out.append(f"{page.relative_to(root)}: {target} (no such file)")
            elif anchor and dest.suffix == ".md" and anchor not in heading_ids(dest.read_text()):
                out.append(f"{page.relative_to(root)}: {target} (no such heading)")
    return out


def _pages(root: Path) -> list[Path]:
    return sorted([root / "README.md", root / "benchmarks" / "README.md", *(root / "docs").glob("*.md")])


def test_every_relative_link_names_a_file_and_a_heading():
    assert broken_links(ROOT, _pages(ROOT)) == []


@pytest.mark.parametrize("link, found", [
    ("[a](b.md#two-words)", []), ("[a](b.md#missing)", ["a.md: b.md#missing (no such heading)"]),
    ("[a](nope.md)", ["a.md: nope.md (no such file)"]), ("[a](#own-heading)", []),
    ("[a](b.md#code-modx-1)", []), ("[a](https://example.org/#x)", [])])
def test_a_broken_link_is_found(tmp_path, link, found):
    (tmp_path / "b.md").write_text("# Two words\n## Code (`mod.x`)\n## Code (`mod.x`)\n")
    (tmp_path / "a.md").write_text(f"# Own heading\n{link}\n")
    assert broken_links(tmp_path, [tmp_path / "a.md"]) == found
