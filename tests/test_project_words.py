"""The project speaks of itself: no tracker numbers, no work-log words, no tools of its making.

Every tracked text file (code, comments, docs, configuration) is read; a sentence that says
"issue 12" or "session 9" tells a reader nothing about the code and dates as soon as it is
written. Say what the thing does, and give a date where history matters (docs/experiments.md).
Technical sessions (a Blender session, an HTTP session) are fine: only a session *number* and
the phrases below are refused.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SUFFIXES = {".py", ".md", ".toml", ".json", ".sh", ".txt", ".cfg", ".yaml", ".yml"}
WORDS = [
    r"\bissues?\s*#?\d+",  # issue 12, issue #11, issues 13
    r"\bthe issue's\b",  # "the targets"
    r"\bsessions?[\s-]+\d+",  # session 9, sessions 8-10, session-9
    r"\bwork[\s-]+sessions?\b",
    r"\bthis session\b",
    r"\bthe device tool\b",
    r"\bclaude\b",
    r"\bchatgpt\b",
    r"\bcopilot\b",
    r"\bAI assistant\b",
]
PATTERN = re.compile("|".join(f"(?:{w})" for w in WORDS), re.IGNORECASE)
# the strings this test and its own docstring must spell out to define the rule
SELF = Path(__file__).resolve()


def tracked_text_files() -> list[Path]:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True)
    names = [n for n in out.stdout.decode().split("\0") if n]
    files = []
    for name in names:
        path = ROOT / name
        if path.resolve() == SELF or not path.is_file():
            continue
        if path.suffix in SUFFIXES or name.startswith(".ci/"):
            files.append(path)
    return files


def test_the_checkout_lists_its_files():
    files = tracked_text_files()
    assert any(p.name == "README.md" for p in files) and len(files) > 50, len(files)


def test_no_tracker_session_or_tool_words():
    hits = []
    for path in tracked_text_files():
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        for number, line in enumerate(text.splitlines(), 1):
            match = PATTERN.search(line)
            if match:
                hits.append(f"{path.relative_to(ROOT)}:{number}: {match.group(0)!r}: "
                            f"{line.strip()[:120]}")
    assert not hits, "words about the work, not the project:\n" + "\n".join(hits)


@pytest.mark.parametrize("text, found", [
    ("fixed in issue 12", True), ("see issue #11", True), ("(issues 13)", True),
    ("session 9 measured", True), ("sessions 8-10 tried", True), ("a session-9 run", True),
    ("in this session", True), ("the device tool", True), ("Against the issue's targets", True),
    ("one Blender session per job", False), ("an ONNX session", False),
    ("scene_id 12", False), ("#11 in the list", False), ("issues a warning", False),
])
def test_the_rule(text, found):
    assert bool(PATTERN.search(text)) is found
