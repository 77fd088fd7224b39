"""Write the pybullet ``random_urdfs`` entries of ``training_objects.json``.

    python datasets/random_urdfs.py            # rewrites the entries with ids 2000-2999

pybullet's wheel ships 1,000 random shapes (``pybullet_data/random_urdfs/NNN/NNN.obj``, zlib
licence). Each entry gets a seeded random size and appearance
(``blender_templates.scene.materials``: plain matte / glossy / metallic colours, two-colour
noise patterns, box-projected training-pool photos), so the set is reproducible from this file.
Shapes 002-201 (but 168, whose file has NaN vertices) are training objects (002-101 trained the
first shipped model, 102-201 were added for the second), scaled to a bounding-box diagonal of
90-170 mm (inside LINEMOD's 200 mm box) (``pretrained_split.train``), 950-957 validation objects
(``pretrained_split.val``); shapes 000 and 001 are the demo's validation objects (ids 1300-1302
keep their own entries).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from posekit.datasets import data_file

HERE = Path(__file__).resolve().parent
BROKEN = {168}  # 168.obj has 35 vertices with NaN coordinates: refused by the renderer
TRAIN_SHAPES = [s for s in range(2, 202) if s not in BROKEN]
VAL_SHAPES = range(950, 958)
PHOTOS = ("astronaut.png", "coffee.png", "rocket.jpg", "hubble_deep_field.jpg", "logo.png",
          "color.png")  # the packaged training pool (blender_templates.photos)


def _rgb(rng) -> list:
    return [round(float(c), 3) for c in rng.uniform(0.02, 0.9, 3)]


def appearance(rng) -> dict:
    kind = rng.choice(["colour", "noise", "photo"], p=[0.35, 0.35, 0.3])
    rough = round(float(rng.uniform(0.15, 0.9)), 2)
    if kind == "colour":
        metallic = round(float(rng.uniform(0.5, 1.0)), 2) if rng.random() < 0.2 else 0.0
        return {"kind": "colour", "rgb": _rgb(rng), "roughness": rough, "metallic": metallic}
    if kind == "noise":
        return {"kind": "noise", "rgb": _rgb(rng), "rgb2": _rgb(rng), "roughness": rough,
                "scale": round(float(rng.uniform(10, 60)), 1), "seed": int(rng.integers(1000))}
    return {"kind": "photo", "photo": str(rng.choice(PHOTOS)), "roughness": rough,
            "scale": round(float(rng.uniform(3, 12)), 1)}


def _diameter_units(shape: int) -> float:
    """Largest vertex-to-vertex distance bound: the bounding-box diagonal, in file units."""
    import pybullet_data

    path = Path(pybullet_data.getDataPath()) / "random_urdfs" / f"{shape:03d}" / f"{shape:03d}.obj"
    v = np.array([line.split()[1:4] for line in path.read_text().splitlines()
                  if line.startswith("v ")], float)
    return float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))


def entry(shape: int, role: str, rng) -> dict:
    if shape in VAL_SHAPES:  # rendered with this rule before the training entries changed
        mm = round(float(rng.uniform(14, 26)), 1)  # about 110-210 mm: some overflow the box
    else:  # training: a bounding-box diagonal of 90-170 mm, inside LINEMOD's 200 mm box
        mm = round(float(rng.uniform(90, 170)) / _diameter_units(shape), 2)
    return {"obj_id": 2000 + shape, "name": f"pybullet_random_{shape:03d}",
            "source": "pip:pybullet_data", "file": f"random_urdfs/{shape:03d}/{shape:03d}.obj",
            "recenter": True, "mm_per_unit": mm, "optional": True,
            "install": "pip install pybullet", "licence": "zlib (Bullet Physics SDK data)",
            "provenance": f"pybullet_data/random_urdfs/{shape:03d}/{shape:03d}.obj in the "
                          f"pybullet wheel; re-centred, {mm} mm per unit; size and appearance "
                          f"drawn by "
                          f"datasets/random_urdfs.py (seed {shape})",
            "role": role, "appearance": appearance(rng)}


def main() -> None:
    path = data_file("training_objects.json")
    data = json.loads(path.read_text())
    keep = [o for o in data["objects"] if not 2000 <= o["obj_id"] < 3000]
    new = [entry(s, "training object of the shipped model", np.random.default_rng(s))
           for s in TRAIN_SHAPES]
    new += [entry(s, "validation object of the shipped model (never trained on)",
                  np.random.default_rng(s)) for s in VAL_SHAPES]
    data["objects"] = keep + new
    demo = data["demo_split"]
    data["pretrained_split"] = {
        "doc": "scripts/train_pretrained.py: the shipped model's training objects (the demo's "
               "training objects + random_urdfs shapes), validation objects (the demo's + "
               "random_urdfs shapes, every choice), test objects (the demo's, scored once).",
        "train": demo["train"] + [2000 + s for s in TRAIN_SHAPES],
        "val": demo["val"] + [2000 + s for s in VAL_SHAPES],
        "test": demo["test"]}
    path.write_text(json.dumps(data, indent=1) + "\n")
    print(f"{path}: {len(new)} random_urdfs entries")


if __name__ == "__main__":
    main()
