"""Synthetic BOP-format folders for tests (JSON ground truth, optionally tiny images)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

K_LM = [572.4114, 0.0, 325.2611, 0.0, 573.57043, 242.04899, 0.0, 0.0, 1.0]
R_FRONT = [1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0]  # object +z towards the camera


def gt_entry(obj_id: int, R=R_FRONT, t=(0.0, 0.0, 1000.0)) -> dict:
    return {"cam_R_m2c": [float(v) for v in np.ravel(R)], "cam_t_m2c": [float(v) for v in t],
            "obj_id": int(obj_id)}


def write_scene(split_dir: Path, scene_id: int, gt: dict[int, list[dict]], *, K=K_LM,
                depth_scale: float = 1.0, gt_info: dict | None = None) -> Path:
    """Write scene_gt.json / scene_camera.json (and scene_gt_info.json) of one scene."""
    scene = Path(split_dir) / f"{scene_id:06d}"
    scene.mkdir(parents=True, exist_ok=True)
    (scene / "scene_gt.json").write_text(json.dumps({str(k): v for k, v in gt.items()}))
    cams = {str(k): {"cam_K": list(K), "depth_scale": depth_scale} for k in gt}
    (scene / "scene_camera.json").write_text(json.dumps(cams))
    if gt_info is not None:
        (scene / "scene_gt_info.json").write_text(
            json.dumps({str(k): v for k, v in gt_info.items()}))
    return scene


def fake_lm(root: Path, frames: dict[int, int]) -> Path:
    """A BOP ``lm`` folder: scene k holds ``frames[k]`` frames of object k (JSON only)."""
    for obj_id, n in frames.items():
        write_scene(Path(root) / "test", obj_id, {i: [gt_entry(obj_id)] for i in range(n)})
    return Path(root)


def fake_lmo(root: Path, counts: dict[int, int], num_images: int = 1214) -> Path:
    """A BOP ``lmo`` folder: scene 2; object k is annotated in its first ``counts[k]`` images."""
    gt = {i: [gt_entry(k) for k in sorted(counts) if i < counts[k]] for i in range(num_images)}
    write_scene(Path(root) / "test", 2, gt)
    return Path(root)


def write_models_info(models_dir: Path, info: dict[int, dict]) -> Path:
    models_dir = Path(models_dir)
    models_dir.mkdir(parents=True, exist_ok=True)
    path = models_dir / "models_info.json"
    path.write_text(json.dumps({str(k): v for k, v in info.items()}))
    return path


def write_png(path: Path, array: np.ndarray) -> Path:
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(array).save(path)
    return path
