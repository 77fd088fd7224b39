"""Contact sheet of real query crops beside templates rendered at their ground-truth pose.

    python scripts/real_contact_sheet.py --bop ../shared/data/bop_mini --size 224 --out out/real

Builds the real query sets of ``bop_mini`` with ``matcher.prepare`` (LINEMOD cat frames 0, 32,
500; the Occlusion-LINEMOD frame with can and cat), renders each object with Cycles through the
query's own crop camera (its stored K and crop-frame pose), and writes ``OUT/sheet.png`` (per
row: real crop | template | masks: red = real only, green = template only, white = both) and
``OUT/sheet.json`` (IoU of the full masks, and the fraction of visible real pixels inside the
template's silhouette). Exit status 1 when any full-mask IoU is below ``--min-iou`` (0.9): the
proof that our crop and camera conventions agree with the real data.

Needs bpy (``pip install -e .[render,data]``); it imports the renderer and the matcher's data
tools side by side, which is why it is a script and not part of either package.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import template_bank as tb


def build_queries(bop: Path, size: int, out: Path) -> list[Path]:
    """The real query sets of bop_mini (written with ``python -m matcher.prepare``)."""
    from matcher.data.cli import main as prepare

    jobs = {
        "lm_cat.h5": ["--dataset", "lm", "--root", str(bop / "lm"), "--split", "split2",
                      "--test-set", "unseen", "--obj-ids", "6"],
        "lmo_can_cat.h5": ["--dataset", "lmo", "--root", str(bop / "lmo"), "--models",
                           str(bop / "lm" / "models"), "--split", "split1", "--test-set", "all",
                           "--obj-ids", "5,6"],
    }
    paths = []
    for name, args in jobs.items():
        path = out / name
        path.unlink(missing_ok=True)
        if prepare([*args, "--size", str(size), "--out", str(path)]) != 0:
            raise SystemExit(f"matcher.prepare failed for {name}")
        paths.append(path)
    return paths


def render_templates(bank: tb.Bank, models: Path, samples: int) -> list[dict]:
    """Render every row's object at the row's crop camera; returns finalize() dicts."""
    from blender_templates.config import make_config
    from blender_templates.objects.sources import discover
    from blender_templates.scene.outputs import finalize
    from blender_templates.scene.render import Renderer

    height, width = bank.image_size
    renderer = Renderer(make_config({"samples": samples, "size_px": width}), width, height)
    out, current = [], None
    try:
        for i in range(len(bank)):
            row = bank[i]
            if int(row["obj_id"]) != current:
                current = int(row["obj_id"])
                renderer.set_object(discover(str(models), [current])[0])
            renderer.set_intrinsics(row["K"], width, height)
            raw = renderer.render(row["R_m2c"], row["t_m2c"])
            out.append(finalize(raw.rgba, raw.depth_m))
    finally:
        renderer.close()
    return out


def iou(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a > 0, b > 0
    return float((a & b).sum() / max((a | b).sum(), 1))


def overlay(real: np.ndarray, template: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8: red = real mask only, green = template only, white = both."""
    real, template = real > 0, template > 0
    image = np.zeros((*real.shape, 3), np.uint8)
    image[real & ~template] = (255, 40, 40)
    image[template & ~real] = (40, 255, 40)
    image[real & template] = (255, 255, 255)
    return image


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bop", type=Path, required=True, help="bop_mini folder (lm/, lmo/)")
    parser.add_argument("--size", type=int, default=224, help="crop side in px")
    parser.add_argument("--samples", type=int, default=32, help="Cycles samples per pixel")
    parser.add_argument("--min-iou", type=float, default=0.9, help="fail below this IoU")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    args = parser.parse_args(argv)
    from PIL import Image

    args.out.mkdir(parents=True, exist_ok=True)
    rows, tiles = [], []
    for path in build_queries(args.bop, args.size, args.out):
        with tb.load_bank(path) as bank:
            templates = render_templates(bank, args.bop / "lm" / "models", args.samples)
            for i, tpl in enumerate(templates):
                q = bank[i]
                visib = q["mask_visib"] > 0
                rows.append({"bank": path.name, "obj_id": int(q["obj_id"]),
                             "scene_id": int(q["scene_id"]), "im_id": int(q["im_id"]),
                             "iou_full_mask": round(iou(q["mask"], tpl["mask"]), 4),
                             "visible_inside_template": round(float(
                                 (visib & (tpl["mask"] > 0)).sum() / max(visib.sum(), 1)), 4)})
                tiles.append(np.concatenate([q["rgb"], tpl["rgb"],
                                             overlay(q["mask"], tpl["mask"])], axis=1))
    Image.fromarray(np.concatenate(tiles, axis=0)).save(args.out / "sheet.png")
    (args.out / "sheet.json").write_text(json.dumps(rows, indent=1))
    for r in rows:
        print(f"{r['bank']:>16} obj {r['obj_id']} scene {r['scene_id']} im {r['im_id']:>4}: "
              f"IoU {r['iou_full_mask']:.3f}, visible inside {r['visible_inside_template']:.3f}")
    worst = min(r["iou_full_mask"] for r in rows)
    print(f"wrote {args.out / 'sheet.png'} ({len(rows)} rows); lowest IoU {worst:.3f}")
    return 0 if worst >= args.min_iou else 1


if __name__ == "__main__":
    raise SystemExit(main())
