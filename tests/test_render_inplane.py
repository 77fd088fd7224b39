"""In-plane variants: rotating one render (--inplane rotate) matches rendering each one.

Exact up to resampling because the lights are fixed in the frame of each view's in-plane-0
camera (``--inplane render`` rolls the light rig with the camera) and the rotation centre is the
principal point. 6 views x 5 in-plane angles (multiples of 72 deg) are rendered both ways.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_render_util import LM_MODELS, iou, needs_bpy

from posekit.geometry.sphere import ViewpointSpec
from template_bank import Bank

pytestmark = [pytest.mark.render, needs_bpy]


def _bank(tmp_path, mode: str):
    from blender_templates.config import make_config
    from blender_templates.objects.sources import discover
    from blender_templates.templates.job import Job, run_job

    sources = (discover(str(LM_MODELS), [6]) if LM_MODELS.is_dir()
               else discover("builtin:suzanne"))
    out = tmp_path / f"{mode}.h5"
    job = Job(sources, ViewpointSpec(0, "upper", 5), out, progress=False)
    cfg = make_config({"size_px": 64, "inplane": mode, "samples": 64, "denoise": "off"})
    return run_job(job, cfg).out


def test_rotated_inplane_variants_match_rendered_ones(tmp_path):
    with Bank(_bank(tmp_path, "rotate")) as a, Bank(_bank(tmp_path, "render")) as b:
        assert len(a) == len(b) == 6 * 5
        for name in ("R_m2c", "t_m2c", "K", "inplane_deg", "view_id"):
            np.testing.assert_array_equal(a.read(name), b.read(name))
        ma, mb = a.read("mask"), b.read("mask")
        ra, rb = a.read("rgb").astype(float), b.read("rgb").astype(float)
        da, db = a.read("depth").astype(float) * 0.1, b.read("depth").astype(float) * 0.1
        angles = a.read("inplane_deg")
    for i in range(len(ma)):
        assert iou(ma[i], mb[i]) >= 0.98, (i, angles[i], iou(ma[i], mb[i]))
        both = (ma[i] & mb[i]).astype(bool)
        mean_diff = np.abs(ra[i] - rb[i])[both].mean()
        # Both are 64-sample renders: about 2 levels of Monte Carlo noise, plus bilinear
        # resampling for angles that are not multiples of 90 deg.
        assert mean_diff < 4.0, (i, angles[i], mean_diff)
        assert np.median(np.abs(da[i] - db[i])[both]) < 1.0  # mm
