"""Write ``unseen_objects.json``: realistic CAD models outside the training families.

    python datasets/unseen_objects.py          # rewrites posekit/datasets/unseen_objects.json

The shipped model's training objects are procedural shapes and pybullet ``random_urdfs``
blobs; a user's objects are household items and machine parts. Validation and test objects
therefore come from other sources, split by *family* (the package and the model they belong
to) so that no family spans two sets:

* validation (every choice): the textured household objects of the ``robosuite`` wheel
  (bottle, bread, can, cereal box, milk carton; not
  the lemon, a near-sphere whose pose no image decides) and links of two robot arms of the
  ``pybullet`` wheel (Franka Panda: textured hand and link 4; KUKA iiwa: untextured links 0
  and 3);
* test (scored once): pybullet props and legged robots: the lego brick, the mug, Aliengo's
  trunk, Laikago's chassis and upper leg, A1's trunk and hip, the Mini Cheetah's body.

Every mesh is used as its file gives it (geometry and, where the OBJ's material names one,
its texture), re-centred on its bounding box and scaled to a 145-180 mm diagonal, the range
of the training objects and inside LINEMOD's 200 mm virtual box. ``robosuite`` is read from
its wheel's files (found by import spec, never imported), so ``pip install --no-deps
robosuite==1.5.2`` is enough; its Python dependencies (MuJoCo, ...) are not needed.
Rendered with ``--models training:posekit/datasets/unseen_objects.json``.
"""

from __future__ import annotations

import json
from pathlib import Path

from posekit.datasets import data_file

HERE = Path(__file__).resolve().parent
ROBOSUITE = {"install": "pip install --no-deps robosuite==1.5.2",
             "licence": "MIT (robosuite, ARISE Initiative; models/assets/objects)"}
PYBULLET = {"install": "pip install pybullet", "licence": "zlib (Bullet Physics SDK data)"}
# (obj_id, name, family, package, file, mm_per_unit, textured)
VAL = [
    (3000, "rs_bottle", "robosuite", "robosuite", "models/assets/objects/meshes/bottle.obj",
     1000.0, True),
    (3001, "rs_bread", "robosuite", "robosuite", "models/assets/objects/meshes/bread.obj",
     1500.0, True),
    (3002, "rs_can", "robosuite", "robosuite", "models/assets/objects/meshes/can.obj",
     1500.0, True),
    (3003, "rs_cereal", "robosuite", "robosuite", "models/assets/objects/meshes/cereal.obj",
     1000.0, True),
    (3005, "rs_milk", "robosuite", "robosuite", "models/assets/objects/meshes/milk.obj",
     1000.0, True),
    (3006, "panda_hand", "franka_panda", "pybullet_data",
     "franka_panda/meshes/visual/hand.obj", 700.0, True),
    (3007, "panda_link4", "franka_panda", "pybullet_data",
     "franka_panda/meshes/visual/link4.obj", 550.0, True),
    (3008, "iiwa_link0", "kuka_iiwa", "pybullet_data", "kuka_iiwa/meshes/link_0.obj", 450.0,
     False),
    (3009, "iiwa_link3", "kuka_iiwa", "pybullet_data", "kuka_iiwa/meshes/link_3.obj", 450.0,
     False),
]
TEST = [
    (3100, "lego_brick", "pybullet_props", "pybullet_data", "lego/lego.obj", 300.0, False),
    (3101, "mug", "pybullet_props", "pybullet_data", "objects/mug.obj", 1000.0, False),
    (3102, "aliengo_trunk", "aliengo", "pybullet_data", "aliengo/meshes/trunk.obj", 240.0,
     True),
    (3103, "laikago_chassis", "laikago", "pybullet_data", "laikago/chassis_zup.obj", 230.0,
     True),
    (3104, "laikago_upper_leg", "laikago", "pybullet_data", "laikago/upper_leg_left.obj",
     450.0, True),
    (3105, "a1_trunk", "a1", "pybullet_data", "a1/meshes/trunk.obj", 350.0, True),
    (3106, "a1_hip", "a1", "pybullet_data", "a1/meshes/hip.obj", 850.0, True),
    (3107, "cheetah_body", "mini_cheetah", "pybullet_data", "mini_cheetah/meshes/mini_body.obj",
     450.0, False),
]


def entry(row: tuple, role: str) -> dict:
    obj_id, name, family, package, file, mm_per_unit, textured = row
    pkg = ROBOSUITE if package == "robosuite" else PYBULLET
    return {"obj_id": obj_id, "name": name, "family": family, "source": f"pip:{package}",
            "file": file, "recenter": True, "mm_per_unit": mm_per_unit, "optional": True,
            "install": pkg["install"], "licence": pkg["licence"], "textured": textured,
            "provenance": f"{package}/{file} in the {package.split('_')[0]} wheel; re-centred "
                          f"on its bounding box, {mm_per_unit:g} mm per unit",
            "role": role}


def build() -> dict:
    val = [entry(r, "out-of-family validation object (every choice; never trained on)")
           for r in VAL]
    test = [entry(r, "out-of-family test object (scored once; never trained on or chosen "
                     "with)") for r in TEST]
    fam = {s: sorted({r[2] for r in rows}) for s, rows in (("val", VAL), ("test", TEST))}
    assert not set(fam["val"]) & set(fam["test"]), "a family spans two sets"
    return {"name": "unseen_objects", "doc": __doc__.strip().split("\n\n")[0],
            "id_min": 3000, "objects": val + test,
            "split": {"doc": "families: no family in two sets", "families": fam,
                      "val": [r[0] for r in VAL], "test": [r[0] for r in TEST]}}


if __name__ == "__main__":
    data_file("unseen_objects.json").write_text(json.dumps(build(), indent=1) + "\n")
