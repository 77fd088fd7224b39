"""The rendered images agree with K and the pose to sub-pixel precision; depth is z-depth in mm.

A flat square (known geometry) is rendered full-frame with the LINEMOD K (fx != fy, principal
point off-centre): the alpha-weighted area and centroid of the silhouette must equal those of the
projected square, and depth must equal the plane's z-depth at every pixel centre. Then a real
mesh (the LM cat, or the built-in monkey when ../shared is absent) is checked against ray casts
through the pixel centres, including the pixel where the object origin projects.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_render_util import LM_MODELS, needs_bpy, write_ply

from posekit.geometry.crops import template_K
from posekit.geometry.poses import look_at, project, transform
from posekit.geometry.sphere import get_preset

pytestmark = [pytest.mark.render, needs_bpy]

LM_K = np.array([[572.4114, 0, 325.2611], [0, 573.57043, 242.04899], [0, 0, 1]])


def _renderer(width, height, **over):
    from blender_templates.config import make_config
    from blender_templates.scene.render import Renderer

    return Renderer(make_config({"samples": 64, "denoise": "off", **over}), width, height)


def _polygon_area_centroid(P):
    x, y = P[:, 0], P[:, 1]
    x1, y1 = np.roll(x, -1), np.roll(y, -1)
    cross = x * y1 - x1 * y
    area = cross.sum() / 2
    return abs(area), np.array([((x + x1) * cross).sum(), ((y + y1) * cross).sum()]) / (6 * area)


@pytest.mark.parametrize("region", [True, False])
def test_square_silhouette_and_depth_match_K_and_pose(tmp_path, region):
    from blender_templates.objects.sources import discover

    half = 20.0
    V = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]])
    path = write_ply(tmp_path / "obj_000001.ply", V, [(0, 1, 2), (0, 2, 3)])
    renderer = _renderer(640, 480, render_region=region)
    renderer.set_object(discover(str(path), units="mm")[0])
    renderer.set_intrinsics(LM_K, 640, 480)
    vv, uu = np.mgrid[0:480, 0:640]
    for view_dir, t in [([0.3, -0.2, 1.0], [30.0, -20.0, 500.0]),
                        ([0.0, 0.5, 1.0], [-60.0, 35.0, 450.0])]:
        R, _ = look_at(np.array(view_dir))
        raw = renderer.render(R, np.array(t))
        alpha = raw.rgba[..., 3].astype(np.float64)
        area = alpha.sum()
        centroid = np.array([(alpha * uu).sum(), (alpha * vv).sum()]) / area
        X = transform(R, np.array(t), V)
        exp_area, exp_centroid = _polygon_area_centroid(project(LM_K, X))
        assert area == pytest.approx(exp_area, rel=2e-3)
        np.testing.assert_allclose(centroid, exp_centroid, atol=0.03)  # px
        normal = np.cross(X[1] - X[0], X[2] - X[0])
        inside = alpha > 0.999
        rays = np.stack([(uu[inside] - LM_K[0, 2]) / LM_K[0, 0],
                         (vv[inside] - LM_K[1, 2]) / LM_K[1, 1], np.ones(inside.sum())], 1)
        z_true = (normal @ X[0]) / (rays @ normal)
        np.testing.assert_allclose(raw.depth_m[inside] * 1000.0, z_true, atol=0.01)  # mm
    renderer.close()


def test_depth_matches_ray_casts_on_a_real_mesh():
    import mathutils
    from mathutils.bvhtree import BVHTree

    from blender_templates.objects.sources import discover
    from blender_templates.scene.outputs import finalize

    size = 64
    src = (discover(str(LM_MODELS), [6]) if LM_MODELS.is_dir() else discover("builtin:suzanne"))
    renderer = _renderer(size, size)
    loaded = renderer.set_object(src[0])
    K = template_K(size)
    renderer.set_intrinsics(K, size, size)
    tree = BVHTree.FromObject(loaded.obj, __import__("bpy").context.evaluated_depsgraph_get())
    views = get_preset("lm").views()
    for i in (0, 77, 200):
        R, t = views.R_m2c[i], views.t_m2c[i]
        raw = renderer.render(R, t)
        out = finalize(raw.rgba, raw.depth_m)
        mask = out["mask"].astype(bool)
        interior = mask & np.roll(mask, 1, 0) & np.roll(mask, -1, 0) & np.roll(mask, 1, 1) \
            & np.roll(mask, -1, 1)
        centre = np.rint(project(K, t[None])[0]).astype(int)  # where the origin projects
        pixels = list(zip(*np.nonzero(interior), strict=True))[::7] + [tuple(centre[::-1])]
        cam_centre = -R.T @ t / 1000.0  # metres, object frame
        errors = []
        for v, u in pixels:
            ray = R.T @ np.linalg.inv(K) @ [u, v, 1.0]
            hit, _, _, dist = tree.ray_cast(mathutils.Vector(cam_centre),
                                            mathutils.Vector(ray / np.linalg.norm(ray)))
            if hit is None or not interior[v, u]:
                continue
            z_true = (R @ (np.array(hit) * 1000.0) + t)[2]
            errors.append(out["depth_mm"][v, u] - z_true)
        errors = np.abs(errors)
        assert len(errors) > 10
        # The depth pass is one sample per pixel, not the pixel centre: allow the surface slope
        # over half a pixel (about 1.6 mm at 64 px); the median is much tighter.
        assert np.median(errors) < 0.5 and np.percentile(errors, 90) < 3.0, errors
        assert out["depth_mm"][centre[1], centre[0]] > 0  # the origin's pixel has depth
    renderer.close()
