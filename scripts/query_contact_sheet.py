"""Contact sheet of synthetic query crops beside their ground-truth template.

    python scripts/query_contact_sheet.py QUERIES.h5 BANK.h5 OUT.png [--max 24] [--cols 3]
    python scripts/query_contact_sheet.py out/q.h5 out/bank.h5 out/sheet.png \
        --models training:all --num-queries 4 --size 128     # renders both first (one command)

For every query (up to ``--max``, spread over the objects) the sheet shows: the query crop |
its visible mask (white) over the full mask (grey) | the nearest template of the same object by
viewing direction (``posekit.geometry.sphere.nearest_view`` on ``view_dir``) from the matching bank
(e.g. ``scripts/render.py --models training:all --preset lm``), with obj_id, visib_fract, the
angle to the template's view and the query's in-plane angle written below. The pairs must show
the same viewpoint (up to the query's small in-plane angle). Also writes ``OUT.json`` with the
per-query angles. Needs numpy, h5py and Pillow only, unless ``--models`` is given: then the
query set (``scripts/render.py --mode queries``) and the matching ``--preset`` bank (default
``lm``) of those objects are rendered first when the files do not exist yet (bpy needed).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

import template_bank as tb
from posekit.geometry.sphere import nearest_view


def _resize(img: np.ndarray, size: int) -> np.ndarray:
    from PIL import Image

    if img.shape[0] == size:
        return img
    return np.asarray(Image.fromarray(img).resize((size, size), Image.BILINEAR))


def build(queries: Path, bank_path: Path, out: Path, max_rows: int = 24, cols: int = 3) -> dict:
    from PIL import Image, ImageDraw

    q = tb.load_bank(queries)
    bank = tb.load_bank(bank_path)
    size = max(q.image_size[0], 96)
    ids = [i for i in q.object_ids if i in bank.object_ids]
    if not ids:
        raise SystemExit(f"error: no object of {queries} is in {bank_path} (queries: "
                         f"{q.object_ids}, bank: {bank.object_ids})")
    picks = []
    per = max(1, max_rows // len(ids))
    for obj_id in ids:
        rows = q.rows_of(obj_id)
        picks += list(range(rows.start, rows.stop))[:per]
    picks = picks[:max_rows]
    q_dirs = q.read("view_dir")
    records, cells = [], []
    for row in picks:
        obj_id = int(q.read("obj_id", row))
        brows = bank.rows_of(obj_id)
        bdirs = bank.read("view_dir", brows)
        idx, angle_deg = nearest_view(bdirs, q_dirs[row][None])
        trow = brows.start + int(idx[0])
        angle = float(angle_deg[0])
        rgb = _resize(q.read("rgb", row), size)
        mask = q.read("mask", row).astype(np.uint8)
        vis = q.read("mask_visib", row).astype(np.uint8)
        m = _resize((mask * 110 + vis * 145).astype(np.uint8), size)
        tpl = _resize(bank.read("rgb", trow), size)
        fract = float(q.read("visib_fract", row))
        inplane = float(q.read("inplane_deg", row)) if "inplane_deg" in q.fields else 0.0
        cell = Image.new("RGB", (3 * size + 8, size + 16))
        cell.paste(Image.fromarray(rgb), (0, 0))
        cell.paste(Image.fromarray(np.stack([m] * 3, -1)), (size + 4, 0))
        cell.paste(Image.fromarray(tpl), (2 * size + 8, 0))
        ImageDraw.Draw(cell).text(
            (2, size + 2), f"obj {obj_id} vis {fract:.2f} d {angle:.1f} ip {round(inplane) % 360}",
            fill=(255, 255, 0))
        cells.append(cell)
        records.append({"row": row, "obj_id": obj_id, "template_row": trow,
                        "view_angle_deg": angle, "visib_fract": fract, "inplane_deg": inplane})
    rows_n = (len(cells) + cols - 1) // cols
    w, h = cells[0].size
    sheet = Image.new("RGB", (cols * (w + 6), rows_n * (h + 6)), (40, 40, 40))
    for i, cell in enumerate(cells):
        sheet.paste(cell, ((i % cols) * (w + 6), (i // cols) * (h + 6)))
    out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(out)
    summary = {"queries": str(queries), "bank": str(bank_path), "pairs": records,
               "max_view_angle_deg": max(r["view_angle_deg"] for r in records)}
    out.with_suffix(".json").write_text(json.dumps(summary, indent=1))
    return summary


def render_inputs(a) -> None:
    """Render the query set and the bank with scripts/render.py when they are missing."""
    script = Path(__file__).resolve().parent / "render.py"
    common = ["--models", a.models, "--size", str(a.size), "--quiet"]
    if a.obj_ids:
        common += ["--obj-ids", a.obj_ids]
    jobs = [(a.queries, ["--mode", "queries", "--num-queries", str(a.num_queries)]),
            (a.bank, ["--preset", a.preset])]
    for out, extra in jobs:
        if out.exists():
            continue
        proc = subprocess.run([sys.executable, str(script), *common, *extra, "--out", str(out)])
        if proc.returncode != 0:
            raise SystemExit(f"error: rendering {out} failed (exit {proc.returncode})")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("queries", type=Path)
    p.add_argument("bank", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--max", type=int, default=24)
    p.add_argument("--cols", type=int, default=3)
    p.add_argument("--models", help="render missing inputs of these objects first, e.g. "
                                    "training:all")
    p.add_argument("--obj-ids", help="with --models: e.g. 1000,1007")
    p.add_argument("--num-queries", type=int, default=4, help="with --models: per object")
    p.add_argument("--size", type=int, default=128, help="with --models: image side")
    p.add_argument("--preset", default="lm", help="with --models: bank viewpoints")
    a = p.parse_args(argv)
    if a.models:
        render_inputs(a)
    s = build(a.queries, a.bank, a.out, a.max, a.cols)
    print(f"wrote {a.out}: {len(s['pairs'])} pairs, largest view angle "
          f"{s['max_view_angle_deg']:.1f} deg")
    return 0


if __name__ == "__main__":
    sys.exit(main())
