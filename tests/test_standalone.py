"""The repository stands alone: no tracked file cites a file outside it or an id defined nowhere in it.

The design lives in docs/design.md and the faults the tests cause in docs/reliability.md; a citation
of a design note or reference folder outside the checkout, or a bare id of an outside test matrix
(a capital letter and a number, which only such a file defines), would leave a reader of this
repository with nothing to follow.
The patterns are assembled from pieces so that this file does not match them itself.
"""

from __future__ import annotations

import re
import subprocess

import pytest

from tests import ROOT

# a sibling folder of the checkout, or the design note by its outside name (docs/design.md is lowercase)
OUTSIDE = re.compile("|".join([re.escape(".." + "/shared"), re.escape("shared" + "/reference"),
                               re.escape("DESIGN" + ".md")]))
# the ids of an outside test matrix: R and 1 to 14 (robot), C and 1 to 10 (checkpoints), D, I or S and
# 1 to 8 (data, datasets, loading), L and 1 to 6 (load); the letter and its number stand alone, so an
# xArm error code of two digits, a camera model (L515) or an encoder (R3M) is not an id
IDS = re.compile(r"\b(?:R(?:1[0-4]|[1-9])|C(?:10|[1-9])|[DIS][1-8]|L[1-6])\b")
# the same ids inside a test's name, where "_" separates the words: test_r7_..., test_a_c2_...
NAME_IDS = re.compile(r"(?:^|_)[rcdils](?:1[0-4]|[1-9])(?=_|$)")
TEST_NAME = re.compile(r"^\s*(?:async\s+)?def (test_\w+)", re.M)
TEXT = (".py", ".md", ".toml", ".xml", ".yaml", ".yml", ".txt", ".cfg", ".ini", ".sh", ".json")


def tracked_text_files() -> dict[str, str]:
    """``{path: text}`` of every text file git tracks or would (untracked, not ignored), as in the work tree."""
    out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT, capture_output=True, text=True, check=True)
    files = {}
    for rel in filter(None, out.stdout.split("\0")):
        path = ROOT / rel
        if not path.is_file() or not (rel.endswith(TEXT) or rel.startswith(".ci/")):
            continue
        try:
            files[rel] = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
    return files


def violations(files: dict[str, str]) -> list[str]:
    """``path:line: what`` for every citation of an outside file, id in a text, or id in a test name."""
    found = []
    for rel, text in files.items():
        for number, line in enumerate(text.splitlines(), 1):
            if m := OUTSIDE.search(line):
                found.append(f"{rel}:{number}: cites {m.group()!r}, a file outside the repository")
            if m := IDS.search(line):
                found.append(f"{rel}:{number}: {m.group()!r}, an id defined nowhere in the repository")
        if rel.endswith(".py"):
            for m in TEST_NAME.finditer(text):
                if NAME_IDS.search(m.group(1)[len("test"):]):
                    number = text.count("\n", 0, m.start(1)) + 1
                    found.append(f"{rel}:{number}: test name {m.group(1)} carries an outside id")
    return found


@pytest.fixture(scope="module")
def files() -> dict[str, str]:
    if not (ROOT / ".git").exists():
        pytest.skip("not a git checkout (the check reads the tracked files): run it in a clone of the repository to un-skip")
    return tracked_text_files()


def test_no_tracked_file_cites_outside_files_or_outside_ids(files):
    assert len(files) > 100 and "docs/design.md" in files and "docs/reliability.md" in files
    found = violations(files)
    assert not found, "\n".join(found[:40])


@pytest.mark.parametrize("line", [
    "see " + ".." + "/shared" + "/reference/safety.md",
    "(" + "DESIGN" + ".md, keys)",
    '"""A policy stall holds (' + "R" + '7)."""',
    "# matrix " + "C" + "2: a kill during a checkpoint write",
    "def test_" + "r1" + "_" + "r2" + "_the_cap(): pass",
    "def test_a_" + "c" + "10" + "(): pass",
])
def test_each_pattern_catches_its_violation(line):
    assert violations({"scratch.py": line + "\n"})


@pytest.mark.parametrize("line", [
    "see docs/design.md and docs/reliability.md",
    "speed errors " + "C24 / C60" + ", a RealSense L515, the R3M encoder, joint_table='X4_1305'",
    "def test_a_190_ms_sdk_stall_keeps_5_hz(): pass",
    "def test_mode_6_and_state_0_to_2(): pass",
    "url = 'https://berkeley.box.com/shared/static/x.pth'",
])
def test_what_is_not_an_outside_citation_passes(line):
    assert violations({"scratch.py": line + "\n"}) == []
