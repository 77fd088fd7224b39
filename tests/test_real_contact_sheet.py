"""Real crops from bop_mini against templates rendered at their ground-truth crop camera."""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.render,
              pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="needs bpy")]


def test_real_queries_match_templates_at_gt_pose(shared_dir, tmp_path):
    run = subprocess.run([sys.executable, str(ROOT / "scripts" / "real_contact_sheet.py"),
                          "--bop", str(shared_dir / "data" / "bop_mini"), "--size", "64",
                          "--samples", "8", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=600,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert run.returncode == 0, run.stdout + run.stderr
    rows = json.loads((tmp_path / "sheet.json").read_text())
    assert [(r["bank"], r["obj_id"], r["im_id"]) for r in rows] == [
        ("lm_cat.h5", 6, 0), ("lm_cat.h5", 6, 32), ("lm_cat.h5", 6, 500),
        ("lmo_can_cat.h5", 5, 3), ("lmo_can_cat.h5", 6, 3)]
    assert min(r["iou_full_mask"] for r in rows) >= 0.9
    # the occluded LM-O objects: their visible pixels lie inside the rendered silhouette
    assert min(r["visible_inside_template"] for r in rows) >= 0.9
    assert (tmp_path / "sheet.png").stat().st_size > 1000
