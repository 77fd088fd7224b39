"""The query-scene configuration (``--set-query KEY=VALUE``): a commented default dict, its
checks, and the distractor pool it specifies (numpy only, no bpy).

Held-out content: the demo's unseen test objects include the procedural L-block
(1008, ``proc:lblock:0``) and dumbbell (1009, ``proc:dumbbell:0``), so by default no distractor
is an L-block or a dumbbell (``RESERVED_TEST_KINDS``): training scenes never show a test shape.
Background photos are split into disjoint pools by name (``backgrounds.PHOTO_POOLS``); the pool
defaults to the scene set's purpose.
"""

from __future__ import annotations

import sys
from pathlib import Path

from posekit.config_merge import merge_config

from ..errors import InputError
from ..objects import procedural

BACKGROUNDS = ("auto", "photos", "hdri", "mixed", "none")
CROPS = ("virtual", "bbox")
PHOTO_POOL_CHOICES = ("auto", "train", "val", "test", "all")
# procedural kinds of the demo's unseen test objects (1008 L-block, 1009 dumbbell)
RESERVED_TEST_KINDS = ("lblock", "dumbbell")
DEFAULT_DISTRACTOR_KINDS = [k for k in procedural.KINDS if k not in RESERVED_TEST_KINDS]
DISTRACTOR_SEED = 500  # distractor i is proc:KIND:(500 + i): seeds no training object uses

QUERY_DEFAULTS: dict = {
    "seed": 0,  # scene randomization seed (not Cycles' sampling seed)
    "scene_id_offset": -1,  # scene_id = offset + global query index; -1: 100000 * seed, so
    # sets made with different seeds merge too
    "crop": "virtual",  # "virtual": LINEMOD virtual-box crop; "bbox": T-LESS bounding-box crop
    "box_side_mm": 200.0,  # virtual box side (0.2 m)
    "bbox_scale": 1.0,  # bbox crop: square side = max(w, h) * this
    "hemisphere": "upper",  # "upper" (z >= 0 view directions, as the lm banks) or "full"
    "distance_mm": [350.0, 650.0],  # target distance from the camera
    "inplane_max_deg": 15.0,  # in-plane angle (virtual) / camera roll (bbox) in +- this
    "offcentre_deg": 12.0,  # source camera yaw / pitch: object off the source image centre
    "jitter_shift": 0.04,  # crop jitter: principal point shift, fraction of the crop side
    "jitter_scale": 0.05,  # crop jitter: focal length scale in 1 +- this
    "occluders": [1, 3],  # distractors placed in front of the target, min..max
    "clutter": [0, 3],  # distractors behind / beside it
    "p_no_occluder": 0.15,  # probability of a scene without occluders
    "occluder_radius_mm": [25.0, 70.0],
    "occluder_overlap": [0.35, 1.3],  # centre offset / (target + occluder radius in px)
    "pool_size": 8,  # distractor meshes in the pool
    "distractor_kinds": DEFAULT_DISTRACTOR_KINDS,  # procedural kinds of the distractors, cycled
    # over the pool; default: every kind but "lblock" and "dumbbell", the shapes of the demo's
    # unseen test objects 1008 / 1009, so that no training scene shows a test shape
    "distractor_meshes": False,  # True: the distractors are the job's other objects (their own
    # meshes and materials: other objects as clutter, as in a user's scene) instead of the
    # procedural pool; the target's own mesh is never its distractor
    "lights": [1, 4],
    "light_energy_w": [120.0, 500.0],  # at 2 m; scaled with the squared distance
    "light_distance_mm": [1000.0, 3000.0],
    "light_saturation_max": 0.3,  # light colours: HSV saturation in [0, this]
    "ambient": [0.1, 0.6],  # world strength (colour = mean background colour)
    "material_hue": 0.02, "material_saturation": 0.2, "material_value": 0.25,
    "material_roughness": 0.25,
    "backgrounds": "auto",  # "auto" (photos if any package ships them, else HDRIs), "photos",
    # "hdri", "mixed", "none", or a folder of images (used whole: photo_pool does not apply)
    "photo_pool": "auto",  # which packaged photos: "train", "val", "test" (disjoint, fixed by
    # name: backgrounds.PHOTO_POOLS), "all"; "auto": "train" for purpose "training", "test"
    # for purpose "test"; validation scenes take photo_pool=val
    "augment": True,  # Pillow augmentations of the final crop
    "augment_params": {},  # overrides of posekit.augment.DEFAULTS
    "min_visib": 0.3,  # re-sample scenes whose target is less visible
    "min_mask_frac": 0.01,  # re-sample scenes whose target mask covers less of the crop
    "max_tries": 25,  # per scene; then the job fails
    "mask_samples": 8,  # Cycles samples of the target-only render (mask, depth)
    "occlusion_eps_mm": 1.0,
    "store_index_pass": False,  # tests: keep the object-index pass of the full render
    "purpose": "training",  # "training": test objects (LM / O-LM / T-LESS) refused; "test": a
    # synthetic test set, any object allowed, and matcher.train refuses the file
    "depth": "scene",  # what the stored `depth` is: the full scene (target, occluders, clutter)
    # as a depth camera sees it; a marker for readers (files without it hold the target alone)
}


def make_query_config(overrides: dict | None = None) -> dict:
    cfg = merge_config(QUERY_DEFAULTS, overrides, "query config", InputError)
    if cfg["crop"] not in CROPS:
        raise InputError(f"--crop {cfg['crop']!r}: expected one of {CROPS}")
    bg = cfg["backgrounds"]
    if bg not in BACKGROUNDS and not Path(bg).is_dir():
        raise InputError(f"--backgrounds {bg!r}: expected one of {BACKGROUNDS} or a folder of "
                         f"images")
    if cfg["photo_pool"] not in PHOTO_POOL_CHOICES:
        raise InputError(f"photo_pool {cfg['photo_pool']!r}: expected one of "
                         f"{PHOTO_POOL_CHOICES}")
    if cfg["depth"] != "scene":
        raise InputError("query config depth: 'scene' is the only value (a format marker)")
    if not 0.0 <= cfg["min_visib"] <= 1.0:
        raise InputError(f"min_visib must be in [0, 1], got {cfg['min_visib']}")
    if cfg["max_tries"] < 1:
        raise InputError("max_tries must be >= 1")
    if cfg["occluders"][1] + cfg["clutter"][1] > cfg["pool_size"]:
        raise InputError("occluders + clutter (max) must not exceed pool_size")
    _check_kinds(cfg["distractor_kinds"], cfg["purpose"])
    return cfg


def _check_kinds(kinds: list, purpose: str) -> None:
    bad = [k for k in kinds if k not in procedural.KINDS]
    if not kinds or bad:
        raise InputError(f"distractor_kinds {kinds!r}: expected a non-empty list of "
                         f"{', '.join(procedural.KINDS)}")
    reserved = sorted(set(kinds) & set(RESERVED_TEST_KINDS))
    if reserved and purpose == "training":
        print(f"warning: distractor_kinds include {reserved}, the shapes of the demo's unseen "
              f"test objects: training scenes will show them", file=sys.stderr)


def photo_pool_of(q: dict) -> str:
    """The photo pool a query config selects ("auto" resolved by purpose)."""
    if q["photo_pool"] != "auto":
        return q["photo_pool"]
    return "test" if q["purpose"] == "test" else "train"


def distractor_pool(q: dict) -> list[tuple[str, int]]:
    """(procedural kind, seed) of each distractor of the pool: the kinds cycled, seeds 500+."""
    kinds = q["distractor_kinds"]
    return [(kinds[i % len(kinds)], DISTRACTOR_SEED + i) for i in range(int(q["pool_size"]))]
