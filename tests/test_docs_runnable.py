"""The manual's runnable examples run: every fenced block of README.md and docs/*.md preceded by
the line ``<!-- runnable -->`` is executed with ``bash -e`` in a fresh temporary directory.

The block sees ``REPO`` (the repository root), the current Python first on ``PATH`` and the
checkout first on ``PYTHONPATH``, so it runs this checkout's code. Mark only blocks that take a
few seconds on small inputs and need no Blender and no ``../shared`` data. The pages' relative
links (``[text](path#heading)``) must name files and headings that exist.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MARKER = "<!-- runnable -->"
TIMEOUT_S = 180


def pages() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _name(path: Path) -> str:
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def blocks(path: Path) -> list[tuple[int, str]]:
    """(line of the opening fence, code) of each marked block; a marker not followed by a
    fenced block is an error."""
    lines = path.read_text(encoding="utf-8").splitlines()
    found = []
    for i, line in enumerate(lines):
        if line.strip() != MARKER:
            continue
        j = i + 1
        while j < len(lines) and not lines[j].strip():
            j += 1
        if j == len(lines) or not lines[j].startswith("```"):
            raise ValueError(f"{_name(path)}:{i + 1}: {MARKER} is not followed by "
                             f"a fenced block")
        end = j + 1
        while end < len(lines) and not lines[end].startswith("```"):
            end += 1
        if end == len(lines):
            raise ValueError(f"{_name(path)}:{j + 1}: unclosed fenced block")
        found.append((j + 1, "\n".join(lines[j + 1:end]) + "\n"))
    return found


CASES = [(path, line, code) for path in pages() for line, code in blocks(path)]


def test_the_manual_has_runnable_blocks():
    assert len(CASES) >= 4, [f"{p.name}:{n}" for p, n, _ in CASES]
    assert len({p for p, _, _ in CASES}) >= 3  # spread over the pages, not one page


@pytest.mark.parametrize("path, line, code", CASES,
                         ids=[f"{_name(p)}:{n}" for p, n, _ in CASES])
def test_block_runs(path, line, code, tmp_path):
    env = dict(os.environ)
    env["REPO"] = str(ROOT)
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    env["PYTHONPATH"] = os.pathsep.join(
        [str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    where = f"{_name(path)}:{line}"
    try:
        out = subprocess.run(["bash", "-e", "-c", code], cwd=tmp_path, env=env,
                             capture_output=True, text=True, timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{where}: the block ran past {TIMEOUT_S} s")
    assert out.returncode == 0, (
        f"{where}: the block exited {out.returncode}\n--- block\n{code}--- stdout (tail)\n"
        f"{out.stdout[-3000:]}\n--- stderr (tail)\n{out.stderr[-3000:]}")


def test_blocks_are_found_with_their_lines(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("text\n\n<!-- runnable -->\n```\necho one\necho two\n```\n\n```\nno\n```\n")
    assert blocks(page) == [(4, "echo one\necho two\n")]
    bad = tmp_path / "bad.md"
    bad.write_text("<!-- runnable -->\nprose, not a block\n")
    with pytest.raises(ValueError, match="not followed"):
        blocks(bad)


def _slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_relative_links_resolve():
    linking = [*pages(), ROOT / "ARCHITECTURE.md", ROOT / "blender_templates" / "README.md",
               *sorted((ROOT / "matcher" / "pretrained").glob("*/MODEL_CARD.md"))]
    broken = []
    for page in linking:
        for match in re.finditer(r"\]\(([^)\s]+)\)", page.read_text(encoding="utf-8")):
            target = match.group(1)
            if re.match(r"[a-z]+:", target):
                continue
            rel, _, anchor = target.partition("#")
            dest = (page.parent / rel).resolve() if rel else page
            if not dest.exists():
                broken.append(f"{_name(page)}: {target} (no such file)")
            elif anchor and dest.suffix == ".md":
                heads = [_slug(line.lstrip("#")) for line in
                         dest.read_text(encoding="utf-8").splitlines() if line.startswith("#")]
                if anchor not in heads:
                    broken.append(f"{_name(page)}: {target} (no such heading)")
    assert not broken, "\n".join(broken)
