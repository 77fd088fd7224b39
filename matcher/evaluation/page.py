"""A report page written twice from one list of blocks: Markdown (``page.md``, figures linked
beside it) and one self-contained HTML file (figures embedded as data URIs, so the file can be
mailed or attached alone).

    page = Page("Title")
    page.heading("Section"); page.text("Words with `code` and **bold**.")
    page.table(["a", "b"], [["1", "2"]]); page.images([(Path("fig.png"), "caption")])
    page.write(Path("out/report"))          # out/report.md and out/report.html

Inline markup in text and cells: ``code``, ``**bold**`` and ``[label](href)``, nothing else. On
load, the HTML page counts its images that decoded and writes ``data-images="loaded/total"`` on
``<body>``; a broken image also gets a visible line (a reader sees the loss, a test reads it).
"""

from __future__ import annotations

import base64
import html
import os
import re
from pathlib import Path

_MIME = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg"}
_STYLE = """body{font-family:system-ui,sans-serif;max-width:1200px;margin:1.5em auto;padding:0 1em;
color:#222}table{border-collapse:collapse;margin:.8em 0}td,th{border:1px solid #bbb;
padding:.25em .6em;text-align:left}th{background:#eee}figure{display:inline-block;margin:.3em;
vertical-align:top}figure img{max-width:560px;height:auto;border:1px solid #ccc}
figcaption{font-size:.85em;max-width:560px}code{background:#f3f3f3;padding:0 .2em}
.broken{color:#b00;font-weight:bold}"""
_CHECK = """<script>
window.addEventListener("load", function () {
  var imgs = document.images, ok = 0;
  for (var i = 0; i < imgs.length; i++) {
    if (imgs[i].complete && imgs[i].naturalWidth > 0) { ok++; continue; }
    var p = document.createElement("p"); p.className = "broken";
    p.textContent = "image failed to load: " + imgs[i].alt;
    imgs[i].parentNode.insertBefore(p, imgs[i]);
  }
  document.body.setAttribute("data-images", ok + "/" + imgs.length);
});
</script>"""


def _inline_html(text: str) -> str:
    out = html.escape(text, quote=False)
    out = re.sub(r"`([^`]+)`", r"<code>\1</code>", out)
    out = re.sub(r"\*\*([^*]+)\*\*", r"<strong>\1</strong>", out)
    return re.sub(r"\[([^\]]+)\]\(([^)\s]+)\)", r'<a href="\2">\1</a>', out)


def _data_uri(path: Path) -> str:
    mime = _MIME.get(path.suffix.lower())
    if mime is None:
        raise ValueError(f"{path}: not a PNG or JPEG image")
    return f"data:{mime};base64,{base64.b64encode(path.read_bytes()).decode('ascii')}"


class Page:
    def __init__(self, title: str):
        self.title, self.blocks = title, []

    def heading(self, text: str, level: int = 2) -> None:
        self.blocks.append(("heading", level, text))

    def text(self, text: str) -> None:
        self.blocks.append(("text", text))

    def table(self, header: list[str], rows: list[list[str]]) -> None:
        if any(len(r) != len(header) for r in rows):
            raise ValueError(f"table {header}: every row needs {len(header)} cells")
        self.blocks.append(("table", header, rows))

    def images(self, figures: list[tuple[Path, str]]) -> None:
        """Figures shown side by side; each an existing PNG or JPEG file and its caption."""
        for path, _ in figures:
            if not Path(path).is_file():
                raise FileNotFoundError(f"{path}: figure not found")
        self.blocks.append(("images", [(Path(p), c) for p, c in figures]))

    def code(self, text: str) -> None:
        self.blocks.append(("code", text))

    def markdown(self, base: Path) -> str:
        """Markdown with figure links relative to ``base`` (the folder of the .md file)."""
        out = [f"# {self.title}", ""]
        for b in self.blocks:
            if b[0] == "heading":
                out += ["#" * b[1] + " " + b[2], ""]
            elif b[0] == "text":
                out += [b[1], ""]
            elif b[0] == "table":
                out += ["| " + " | ".join(b[1]) + " |", "|" + "---|" * len(b[1])]
                out += ["| " + " | ".join(r) + " |" for r in b[2]] + [""]
            elif b[0] == "images":
                for p, c in b[1]:
                    out.append(f"![{c}]({os.path.relpath(p, base)})")
                out.append("")
            else:
                out += ["```", b[1], "```", ""]
        return "\n".join(out)

    def html(self) -> str:
        """One self-contained page: every figure embedded."""
        out = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
               f"<title>{html.escape(self.title)}</title><style>{_STYLE}</style></head><body>",
               f"<h1>{html.escape(self.title)}</h1>"]
        for b in self.blocks:
            if b[0] == "heading":
                out.append(f"<h{b[1]}>{_inline_html(b[2])}</h{b[1]}>")
            elif b[0] == "text":
                out.append(f"<p>{_inline_html(b[1])}</p>")
            elif b[0] == "table":
                head = "".join(f"<th>{_inline_html(h)}</th>" for h in b[1])
                body = "".join("<tr>" + "".join(f"<td>{_inline_html(c)}</td>" for c in r) +
                               "</tr>" for r in b[2])
                out.append(f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")
            elif b[0] == "images":
                out.append("<div>" + "".join(
                    f'<figure><img src="{_data_uri(p)}" alt="{html.escape(c)}">'
                    f"<figcaption>{_inline_html(c)}</figcaption></figure>" for p, c in b[1]) +
                    "</div>")
            else:
                out.append(f"<pre><code>{html.escape(b[1])}</code></pre>")
        out += [_CHECK, "</body></html>"]
        return "\n".join(out)

    def write(self, stem: Path) -> tuple[Path, Path]:
        """``stem``.md and ``stem``.html, each written whole (temporary file, then rename)."""
        stem = Path(stem)
        paths = stem.with_suffix(".md"), stem.with_suffix(".html")
        for path, text in zip(paths, (self.markdown(stem.parent), self.html()), strict=True):
            tmp = path.with_name(path.name + ".tmp")
            tmp.write_text(text + "\n", encoding="utf-8")
            os.replace(tmp, path)
        return paths
