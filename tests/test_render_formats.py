"""Mesh formats other than PLY: OBJ, STL and glTF import, with their units inferred."""

from __future__ import annotations

import numpy as np
import pytest
from test_render_util import box_mesh, needs_bpy, validate

from posekit.geometry.sphere import ViewpointSpec
from template_bank import Bank

pytestmark = [pytest.mark.render, needs_bpy]


def _write_obj(path, scale):
    v, f = box_mesh()
    lines = [f"v {x * scale:.6f} {y * scale:.6f} {z * scale:.6f}" for x, y, z in v]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f]
    path.write_text("\n".join(lines) + "\n")
    return path


def _write_stl(path, scale):
    v, f = box_mesh()
    out = ["solid box"]
    for tri in f:
        out += ["facet normal 0 0 0", "outer loop"]
        out += [f"vertex {x * scale:.6f} {y * scale:.6f} {z * scale:.6f}"
                for x, y, z in v[list(tri)]]
        out += ["endloop", "endfacet"]
    path.write_text("\n".join(out + ["endsolid box"]) + "\n")
    return path


def _write_glb(path):
    import bpy

    from blender_templates.scene.stage import new_scene

    new_scene()
    bpy.ops.mesh.primitive_cube_add(size=0.05)  # metres, as glTF requires
    bpy.ops.export_scene.gltf(filepath=str(path), export_format="GLB")
    return path


def _render(path, tmp_path, units="auto"):
    from blender_templates.config import make_config
    from blender_templates.objects.sources import discover
    from blender_templates.templates.job import Job, run_job

    job = Job(discover(str(path), units=units), ViewpointSpec(0, "upper", 1),
              tmp_path / f"{path.stem}.h5", progress=False)
    out = run_job(job, make_config({"size_px": 32, "samples": 4})).out
    assert validate(out).returncode == 0
    with Bank(out) as bank:
        return bank.objects[0], bank.read("mask")


@pytest.mark.parametrize("writer, scale, unit", [(_write_obj, 0.001, "m"),
                                                 (_write_stl, 0.1, "cm")])
def test_obj_and_stl_with_inferred_units(tmp_path, writer, scale, unit):
    path = writer(tmp_path / f"part{unit}.{'obj' if writer is _write_obj else 'stl'}", scale)
    obj, mask = _render(path, tmp_path)
    assert obj.mesh_units == unit and obj.diameter_mm == pytest.approx(78.1, abs=0.1)
    assert mask.sum(axis=(1, 2)).min() > 20


def test_gltf_binary(tmp_path):
    obj, mask = _render(_write_glb(tmp_path / "cube.glb"), tmp_path)
    assert obj.mesh_units == "m" and obj.diameter_mm == pytest.approx(50 * np.sqrt(3), rel=1e-3)
