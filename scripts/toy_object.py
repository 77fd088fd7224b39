"""Coloured boxes as stand-in objects, drawn without Blender: every matcher command in seconds.

    python scripts/toy_object.py --out toy [--objects 2] [--size 224] [--level 1]
        [--inplane-steps 1] [--queries 0] [--frames 2] [--seed 0] [--test-set]

Each object is a box (object 1: 80 x 50 x 30 mm, object 2: 60 x 40 x 70 mm, ...) whose six faces
carry six colours with stripes, so that every view and in-plane angle looks different. The
images come from the project's numpy rasteriser (``matcher.data.raster``: exact silhouettes and
depth), not from Blender: no lights, no materials, no realism. Use them to try the commands and
to check a set-up, never to measure a network. Writes under ``--out``:

- ``bank.h5``: the template bank (kind ``templates``): the upper-hemisphere views of icosphere
  ``--level`` times ``--inplane-steps`` in-plane angles, 400 mm away, seen through the 0.2 m
  virtual-box crop camera at ``--size`` px (``posekit.geometry.crops.template_K``), as
  ``scripts/render.py`` renders them;
- ``queries.h5`` (with ``--queries N``): N occluded crops per object at random views (up to 15
  deg of roll, a grey occluder over up to 40 % of the box, a blocky background), kind
  ``queries``, marked ``purpose = "training"`` (``"test"`` with ``--test-set``, which
  ``matcher.train`` refuses);
- ``bop/``: a BOP dataset folder (``--frames`` 640 x 480 photographs per object at random poses
  500-800 mm away, LINEMOD's camera): ``bop/models/`` (PLY meshes and ``models_info.json``),
  ``bop/test/OBJ_ID/`` (``rgb/``, ``depth/``, ``mask/``, ``mask_visib/`` and the three JSON
  files) and ``bop/detections.json`` (BOP's default detections, from the true boxes);
- ``photo.png``, ``photo_K.txt`` (``fx,fy,cx,cy``) and ``photo_box.txt`` (``x,y,w,h``): the
  first frame of object 1, ready for ``matcher.predict --image --K --box``.

Deterministic: the same arguments write the same files. Needs numpy and h5py (the matcher's
rasteriser is numpy only).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

import template_bank as tb
from matcher.data.raster import render_depth_mm
from posekit.bop import write as bop_write
from posekit.geometry.crops import mask_box, template_K
from posekit.geometry.poses import apply_inplane, look_at
from posekit.geometry.sphere import ViewpointSpec
from template_bank.h5util import sha256_file
from template_bank.schema import FIELDS_BY_NAME

SIZES_MM = [(80, 50, 30), (60, 40, 70), (100, 30, 30), (45, 45, 90), (70, 70, 25)]
FACE_COLOURS = np.array([[230, 60, 50], [60, 170, 70], [50, 90, 220], [240, 200, 40],
                         [200, 70, 200], [60, 200, 210]], np.float64)
K_PHOTO = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
PHOTO_HW = (480, 640)
PRODUCER = "scripts/toy_object.py 1.0"


def box_mesh(size_mm) -> tuple[np.ndarray, np.ndarray]:
    """(8, 3) vertices (mm, centred) and (12, 3) outward-facing triangles of a box."""
    h = np.asarray(size_mm, np.float64) / 2
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * h
    f = [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],
         [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]
    return v, np.array(f)


def draw(obj: int, K: np.ndarray, R: np.ndarray, t: np.ndarray, hw: tuple[int, int]):
    """RGB (uint8), mask (uint8 0/1) and depth (float32 mm) of box ``obj`` at a pose."""
    size = np.asarray(SIZES_MM[(obj - 1) % len(SIZES_MM)], np.float64)
    v, f = box_mesh(size)
    depth = render_depth_mm(v, f, K, R, t, hw).astype(np.float32)
    mask = depth > 0
    rgb = np.zeros((*hw, 3), np.uint8)
    if mask.any():
        ys, xs = np.nonzero(mask)
        rays = np.linalg.solve(K, np.stack([xs, ys, np.ones_like(xs)]).astype(np.float64))
        X = (R.T @ (rays * depth[ys, xs] - t[:, None])).T  # surface points, object frame
        rel = X / (size / 2)
        axis = np.abs(rel).argmax(1)
        face = 2 * axis + (rel[np.arange(len(X)), axis] > 0)
        colours = np.roll(FACE_COLOURS, obj - 1, axis=0)[face]
        along = X[np.arange(len(X)), (axis + 1) % 3]  # stripes across each face
        shade = 0.7 + 0.3 * (np.sin(along / 6.0 + face) > 0)
        rgb[ys, xs] = np.clip(colours * shade[:, None], 0, 255).astype(np.uint8)
    return rgb, mask.astype(np.uint8), depth


def background(rng, hw, block: int) -> np.ndarray:
    h, w = hw
    small = rng.integers(40, 200, (-(-h // block), -(-w // block), 3), dtype=np.uint8)
    return small.repeat(block, 0).repeat(block, 1)[:h, :w]


def objects(obj_ids, models_dir: Path) -> list[tb.ObjectInfo]:
    info, out = {}, []
    for obj in obj_ids:
        v, f = box_mesh(SIZES_MM[(obj - 1) % len(SIZES_MM)])
        ply = models_dir / f"obj_{obj:06d}.ply"
        bop_write.write_ply(ply, v, f)
        diameter = float(np.linalg.norm(v.max(0) - v.min(0)))
        info[obj] = bop_write.models_info_entry(v, diameter, {})
        out.append(tb.ObjectInfo(obj, f"box{obj}", diameter, {}, sha256_file(ply), "mm"))
    bop_write.write_json(models_dir / "models_info.json", info)
    return out


def template_rows(obj_ids, size: int, level: int, inplane_steps: int) -> dict:
    views = ViewpointSpec(level, "upper", inplane_steps).views()
    K = template_K(size)
    rows = {k: [] for k in ("rgb", "mask", "depth_mm", "R_m2c", "t_m2c", "K", "obj_id",
                            "view_dir", "inplane_deg", "view_id", "level")}
    for obj in obj_ids:
        for i in range(len(views)):
            rgb, mask, depth = draw(obj, K, views.R_m2c[i], views.t_m2c[i], (size, size))
            for key, value in (("rgb", rgb), ("mask", mask), ("depth_mm", depth),
                               ("R_m2c", views.R_m2c[i]), ("t_m2c", views.t_m2c[i]),
                               ("K", K), ("obj_id", obj), ("view_dir", views.view_dir[i]),
                               ("inplane_deg", views.inplane_deg[i]),
                               ("view_id", views.view_id[i]), ("level", views.level[i])):
                rows[key].append(value)
    return typed(rows)


def typed(rows: dict) -> dict:
    """Lists of per-row values as arrays of the schema's dtypes (``template_bank.schema``)."""
    out = {}
    for key, values in rows.items():
        field = FIELDS_BY_NAME.get("depth" if key == "depth_mm" else key)
        dtype = np.float32 if key == "depth_mm" else field.dtype
        out[key] = np.asarray(values).astype(dtype)
    return out


def random_view(rng) -> np.ndarray:
    d = rng.normal(size=3)
    d[2] = abs(d[2]) + 0.2  # upper hemisphere, as the templates
    return d / np.linalg.norm(d)


def query_rows(obj_ids, size: int, n: int, rng) -> dict:
    K = template_K(size)
    rows = {k: [] for k in ("rgb", "mask", "mask_visib", "visib_fract", "R_m2c", "t_m2c", "K",
                            "obj_id", "view_dir", "scene_id", "im_id", "inst_id", "crop_flags")}
    for obj in obj_ids:
        for q in range(n):
            d = random_view(rng)
            R, t = look_at(d, 400.0)
            R, t = apply_inplane(R, t, rng.uniform(-15, 15))
            rgb, mask, _ = draw(obj, K, R, t, (size, size))
            occ = np.zeros_like(mask)
            ys, xs = np.nonzero(mask)
            if len(xs):
                x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
                w = int((x1 - x0) * rng.uniform(0, 0.4))
                if rng.random() < 0.5:  # from the left or from the right
                    occ[y0:y1, x0:x0 + w] = 1
                else:
                    occ[y0:y1, x1 - w:x1] = 1
            visib = mask & (1 - occ)
            img = np.where(mask[..., None] > 0, rgb, background(rng, (size, size), size // 8))
            img = np.where(occ[..., None] > 0, np.uint8(128), img)
            for key, value in (("rgb", img), ("mask", mask), ("mask_visib", visib),
                               ("visib_fract", visib.sum() / max(mask.sum(), 1)),
                               ("R_m2c", R), ("t_m2c", t), ("K", K), ("obj_id", obj),
                               ("view_dir", d), ("scene_id", obj), ("im_id", q),
                               ("inst_id", 0), ("crop_flags", 0)):
                rows[key].append(value)
    return typed(rows)


def write_frames(root: Path, obj_ids, n: int, rng) -> list[dict]:
    """BOP scenes (one per object, ``n`` frames each); returns the default detections."""
    detections = []
    for obj in obj_ids:
        scene = root / "test" / f"{obj:06d}"
        for sub in ("rgb", "depth", "mask", "mask_visib"):
            (scene / sub).mkdir(parents=True, exist_ok=True)
        cams, gts, infos = {}, {}, {}
        for im in range(n):
            R, _ = look_at(random_view(rng), 1.0)
            R, _ = apply_inplane(R, np.zeros(3), rng.uniform(0, 360))
            z = rng.uniform(500, 800)
            t = np.array([rng.uniform(-0.15, 0.15) * z, rng.uniform(-0.1, 0.1) * z, z])
            rgb, mask, depth = draw(obj, K_PHOTO, R, t, PHOTO_HW)
            photo = np.where(mask[..., None] > 0, rgb, background(rng, PHOTO_HW, 32))
            name = f"{im:06d}"
            bop_write.write_png(scene / "rgb" / f"{name}.png", photo)
            bop_write.write_png(scene / "depth" / f"{name}.png",
                                np.round(depth * 10).astype(np.uint16))  # depth_scale 0.1 mm
            for sub in ("mask", "mask_visib"):
                bop_write.write_png(scene / sub / f"{name}_000000.png", mask * np.uint8(255))
            cams[im] = bop_write.camera_entry(K_PHOTO, 0.1)
            gts[im] = [bop_write.gt_entry(obj, R, t)]
            infos[im] = [bop_write.gt_info_entry(mask, mask, depth > 0)]
            detections.append({"scene_id": obj, "image_id": im, "category_id": obj,
                               "bbox": [int(v) for v in mask_box(mask)], "score": 1.0,
                               "time": 0.0})
        bop_write.write_json(scene / "scene_camera.json", cams)
        bop_write.write_json(scene / "scene_gt.json", gts)
        bop_write.write_json(scene / "scene_gt_info.json", infos)
    return detections


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="output folder (new or empty)")
    p.add_argument("--objects", type=int, default=2, help="number of boxes (ids 1..N)")
    p.add_argument("--size", type=int, default=224, help="template and query size, px")
    p.add_argument("--level", type=int, default=1, help="icosphere level of the template views")
    p.add_argument("--inplane-steps", type=int, default=1, help="in-plane angles per view")
    p.add_argument("--queries", type=int, default=0, help="query crops per object")
    p.add_argument("--frames", type=int, default=2, help="BOP photographs per object")
    p.add_argument("--seed", type=int, default=0, help="seed of the queries and photographs")
    p.add_argument("--test-set", action="store_true", help="mark the queries as a test set")
    a = p.parse_args(argv)
    if a.out.exists() and any(a.out.iterdir()):
        print(f"toy_object: {a.out} is not empty", file=sys.stderr)
        return 2
    if a.objects < 1 or a.size < 16 or a.frames < 1 or a.queries < 0 or a.inplane_steps < 1:
        print("toy_object: --objects >= 1, --size >= 16, --frames >= 1, --queries >= 0 and "
              "--inplane-steps >= 1 please", file=sys.stderr)
        return 2
    rng = np.random.default_rng(a.seed)
    obj_ids = list(range(1, a.objects + 1))
    models = a.out / "bop" / "models"
    models.mkdir(parents=True)
    infos = objects(obj_ids, models)
    config = {"toy_object": {"size": a.size, "level": a.level,
                             "inplane_steps": a.inplane_steps, "seed": a.seed}}
    bank = tb.save_bank(a.out / "bank.h5", "templates", infos,
                        template_rows(obj_ids, a.size, a.level, a.inplane_steps),
                        config=config, producer=PRODUCER)
    print(f"{bank}: {len(tb.load_bank(bank))} templates of {len(obj_ids)} objects")
    if a.queries:
        qcfg = {**config, "queries": {"purpose": "test" if a.test_set else "training"}}
        path = tb.save_bank(a.out / "queries.h5", "queries", infos,
                            query_rows(obj_ids, a.size, a.queries, rng),
                            config=qcfg, producer=PRODUCER)
        print(f"{path}: {a.queries * len(obj_ids)} query crops")
    dets = write_frames(a.out / "bop", obj_ids, a.frames, rng)
    bop_write.write_json(a.out / "bop" / "detections.json", dets)
    first = dets[0]
    (a.out / "photo.png").write_bytes(
        (a.out / "bop" / "test" / "000001" / "rgb" / "000000.png").read_bytes())
    fx, fy, cx, cy = K_PHOTO[0, 0], K_PHOTO[1, 1], K_PHOTO[0, 2], K_PHOTO[1, 2]
    (a.out / "photo_K.txt").write_text(f"{fx},{fy},{cx},{cy}\n")
    (a.out / "photo_box.txt").write_text(",".join(map(str, first["bbox"])) + "\n")
    print(f"{a.out / 'bop'}: {len(dets)} photographs; {a.out / 'photo.png'} with its K and box")
    return 0


if __name__ == "__main__":
    sys.exit(main())
