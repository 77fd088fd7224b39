"""The report of ``benchmarks/search.py``: its markdown table (one row per bank size and cell
store, times in ms) and the log-log figure of cost against bank size."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def table(results: list[dict]) -> str:
    lines = ["| templates | store | single ms (x floor) | batched ms/query | read floor ms | "
             "store MB | top-1 = fp32 | coarse-to-fine: ms single, recall, speed-up |",
             "|---|---|---|---|---|---|---|---|"]
    for r in results:
        for kind, s in r["stores"].items():
            c2f = "; ".join(f"{name} ({c['coarse_rows']:,} coarse): {c['ms_single']:.1f} ms, "
                            f"{c['recall_top1']:.1%}, {c['speedup']:.1f}x"
                            for name, c in s["coarse_to_fine"].items())
            lines.append(f"| {r['templates']:,} | {kind} | {s['ms_single']:.1f} "
                         f"({s['single_over_floor']:.2f}x) | {s['ms_batched']:.2f} | "
                         f"{s['ms_read_floor']:.1f} | {s['store_MB']:.0f} | "
                         f"{s['top1_agree_fp32']:.1%} | {c2f} |")
    return "\n".join(lines) + "\n"


def figure(results: list[dict], path: Path) -> None:
    """Log-log cost vs bank size (Pillow: matplotlib is not a dependency)."""
    from PIL import Image, ImageDraw

    series = {}
    for r in results:
        for kind, s in r["stores"].items():
            for key, val in (("single", s["ms_single"]), ("batched", s["ms_batched"]),
                             ("read floor", s["ms_read_floor"])):
                series.setdefault(f"{kind} {key}", []).append((r["templates"], val))
            for name, c in s["coarse_to_fine"].items():
                series.setdefault(f"{kind} c2f {name}", []).append((r["templates"],
                                                                     c["ms_single"]))
    pts = [p for v in series.values() for p in v]
    lx = np.log10([p[0] for p in pts])
    ly = np.log10([max(p[1], 1e-3) for p in pts])
    x0, x1, y0, y1 = np.floor(lx.min()), np.ceil(lx.max()), np.floor(ly.min()), np.ceil(ly.max())
    w, h, m = 900, 600, 70
    img = Image.new("RGB", (w + 260, h), "white")
    d = ImageDraw.Draw(img)

    def xy(n, ms):
        return (m + (np.log10(n) - x0) / (x1 - x0) * (w - 2 * m),
                h - m - (np.log10(max(ms, 1e-3)) - y0) / (y1 - y0) * (h - 2 * m))
    d.rectangle([m, m, w - m, h - m], outline="black")
    for e in range(int(x0), int(x1) + 1):
        px = xy(10 ** e, 10 ** y0)[0]
        d.line([px, h - m, px, h - m + 5], fill="black")
        d.text((px - 12, h - m + 8), f"1e{e}", fill="black")
    for e in range(int(y0), int(y1) + 1):
        py = xy(10 ** x0, 10 ** e)[1]
        d.line([m - 5, py, m, py], fill="black")
        d.text((m - 45, py - 5), f"{10.0 ** e:g}", fill="black")
    d.text((w / 2 - 40, h - 30), "templates", fill="black")
    d.text((10, m - 30), "ms per query (log-log)", fill="black")
    colors = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
              "#7f7f7f", "#bcbd22", "#17becf", "#000000", "#aec7e8", "#98df8a", "#ff9896"]
    for i, (name, v) in enumerate(series.items()):
        c = colors[i % len(colors)]
        p = [xy(*q) for q in sorted(v)]
        if len(p) > 1:
            d.line(p, fill=c, width=2)
        for px, py in p:
            d.ellipse([px - 3, py - 3, px + 3, py + 3], fill=c)
        d.line([w + 10, m + 18 * i + 6, w + 30, m + 18 * i + 6], fill=c, width=3)
        d.text((w + 35, m + 18 * i), name, fill="black")
    img.save(path)
