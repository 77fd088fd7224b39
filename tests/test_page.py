"""matcher.evaluation.page: one list of blocks, two files (Markdown with linked figures, HTML with
embedded ones); the HTML page opened in a real headless browser counts its decoded images."""

import base64
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from matcher.evaluation.page import Page

Image = pytest.importorskip("PIL.Image")


def _png(path: Path, seed=0) -> Path:
    rng = np.random.default_rng(seed)
    Image.fromarray(rng.integers(0, 255, (30, 50, 3), dtype=np.uint8)).save(path)
    return path


def _page(tmp_path) -> tuple[Page, Path]:
    (tmp_path / "figs").mkdir()
    fig = _png(tmp_path / "figs" / "a.png")
    page = Page("Report")
    page.images([(fig, "the photo, posed")])
    page.table(["what", "value"], [["Acc15", "**5 / 5**"], ["cmd", "`python -m x`"]])
    page.heading("More")
    page.text("See [the docs](docs/a.md) and `code` <here>.")
    page.code("python -m matcher.predict --help")
    return page, fig


def test_markdown_links_figures_relative_to_the_file(tmp_path):
    page, _ = _page(tmp_path)
    (tmp_path / "out").mkdir()
    md_path, html_path = page.write(tmp_path / "out" / "report")
    md = md_path.read_text()
    assert md.startswith("# Report\n") and "![the photo, posed](../figs/a.png)" in md
    assert "| what | value |\n|---|---|\n| Acc15 | **5 / 5** |" in md
    assert "## More" in md and "```\npython -m matcher.predict --help\n```" in md
    assert html_path.suffix == ".html" and not list((tmp_path / "out").glob("*.tmp"))


def test_html_embeds_every_figure_and_escapes_text(tmp_path):
    page, fig = _page(tmp_path)
    text = page.html()
    uris = re.findall(r'src="data:image/png;base64,([^"]+)"', text)
    assert len(uris) == 1 and base64.b64decode(uris[0]) == fig.read_bytes()
    assert 'src="' not in text.replace('src="data:', "")  # nothing outside the file
    assert "<strong>5 / 5</strong>" in text and "<code>python -m x</code>" in text
    assert '<a href="docs/a.md">the docs</a>' in text and "&lt;here&gt;" in text
    assert text.count("<tr>") == 3  # header + 2 rows


def test_bad_blocks_are_refused_naming_them(tmp_path):
    page = Page("x")
    with pytest.raises(ValueError, match=r"\['a', 'b'\]: every row needs 2 cells"):
        page.table(["a", "b"], [["1"]])
    with pytest.raises(FileNotFoundError, match="missing.png"):
        page.images([(tmp_path / "missing.png", "c")])
    (tmp_path / "f.gif").write_bytes(b"GIF89a")
    page.images([(tmp_path / "f.gif", "c")])
    with pytest.raises(ValueError, match="f.gif: not a PNG or JPEG"):
        page.html()


def _browser() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if shutil.which(name):
            return shutil.which(name)
    pytest.skip("needs a headless Chromium (Debian: apt-get install chromium)")


def rendered_dom(html_file: Path) -> str:
    """The page's DOM after its load handlers ran, from a real headless Chromium."""
    proc = subprocess.run([_browser(), "--headless", "--no-sandbox", "--disable-gpu",
                           "--virtual-time-budget=10000", "--dump-dom", html_file.as_uri()],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


def test_a_browser_loads_every_image_and_flags_a_broken_one(tmp_path):
    page, _ = _page(tmp_path)
    _, html_file = page.write(tmp_path / "report")
    dom = rendered_dom(html_file)
    assert 'data-images="1/1"' in dom and "<table>" in dom
    broken = tmp_path / "broken.html"
    broken.write_text(html_file.read_text().replace("base64,iVBOR", "base64,XXXX"))
    dom = rendered_dom(broken)
    assert 'data-images="0/1"' in dom and "image failed to load: the photo, posed" in dom
