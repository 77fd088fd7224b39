"""Materials of the rendered object: vertex colours, image texture, or plain grey (principled).

As in the reference: LINEMOD meshes carry vertex colours (sRGB bytes in the PLY, linear once in
Blender), T-LESS meshes get a grey 0.4 principled material. Meshes imported with their own
textured materials (OBJ + MTL, glTF) keep them.

Training objects may name an ``appearance`` (``posekit/datasets/training_objects.json``:
varied appearance so that a network trained on them meets colours, textures and gloss it has
not seen): ``appearance_material`` builds it. Kinds and keys (colours linear RGB in [0, 1],
``scale`` in texture repeats per metre of the object frame, ``metallic`` / ``roughness`` in
[0, 1]):

* ``{"kind": "colour", "rgb": [r, g, b], "roughness", "metallic"}``: a plain matte or glossy
  colour (T-LESS-like objects);
* ``{"kind": "noise", "rgb": [...], "rgb2": [...], "scale", "seed", "roughness"}``: a procedural
  noise pattern between two colours (4D noise, ``seed`` is its fourth coordinate);
* ``{"kind": "photo", "photo": FILE NAME, "scale", "roughness"}``: a packaged training-pool
  photo (``blender_templates.photos``), box-projected in object coordinates (no UVs needed).
"""

from __future__ import annotations

from pathlib import Path

import bpy


def _principled(name: str, roughness: float):
    material = bpy.data.materials.new(name)
    if bpy.app.version < (5, 0, 0):  # 5.0 always uses nodes and deprecates the flag
        material.use_nodes = True
    nodes = material.node_tree.nodes
    bsdf = next(n for n in nodes if n.type == "BSDF_PRINCIPLED")
    bsdf.inputs["Roughness"].default_value = float(roughness)
    return material, bsdf


def vertex_colour_material(name: str, attribute: str, roughness: float):
    """Principled BSDF whose base colour is the colour attribute ``attribute``."""
    material, bsdf = _principled(name, roughness)
    node = material.node_tree.nodes.new("ShaderNodeAttribute")
    node.attribute_type = "GEOMETRY"
    node.attribute_name = attribute
    material.node_tree.links.new(node.outputs["Color"], bsdf.inputs["Base Color"])
    return material


def image_material(name: str, image, uv_map: str, roughness: float):
    """Principled BSDF with an image texture sampled through the UV map ``uv_map``."""
    material, bsdf = _principled(name, roughness)
    tex = material.node_tree.nodes.new("ShaderNodeTexImage")
    tex.image = image
    uv = material.node_tree.nodes.new("ShaderNodeUVMap")
    uv.uv_map = uv_map
    material.node_tree.links.new(uv.outputs["UV"], tex.inputs["Vector"])
    material.node_tree.links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    return material


def grey_material(name: str, grey: float, roughness: float):
    """Principled BSDF with a uniform linear grey base colour."""
    material, bsdf = _principled(name, roughness)
    bsdf.inputs["Base Color"].default_value = (grey, grey, grey, 1.0)
    material.diffuse_color = (grey, grey, grey, 1.0)  # what Workbench shows
    return material


def _object_coords(material, scale: float):
    """Object-frame coordinates (metres) scaled by ``scale`` repeats per metre."""
    nodes, links = material.node_tree.nodes, material.node_tree.links
    coords = nodes.new("ShaderNodeTexCoord")
    mapping = nodes.new("ShaderNodeMapping")
    mapping.inputs["Scale"].default_value = (scale, scale, scale)
    links.new(coords.outputs["Object"], mapping.inputs["Vector"])
    return mapping.outputs["Vector"]


def appearance_material(name: str, appearance: dict, photo_dir: Path | None = None):
    """The material of an ``appearance`` dict (kinds and keys in the module docstring)."""
    kind = appearance.get("kind")
    material, bsdf = _principled(name, float(appearance.get("roughness", 0.5)))
    bsdf.inputs["Metallic"].default_value = float(appearance.get("metallic", 0.0))
    nodes, links = material.node_tree.nodes, material.node_tree.links
    rgb = tuple(appearance.get("rgb", (0.5, 0.5, 0.5)))
    if kind == "colour":
        bsdf.inputs["Base Color"].default_value = (*rgb, 1.0)
        material.diffuse_color = (*rgb, 1.0)
    elif kind == "noise":
        noise = nodes.new("ShaderNodeTexNoise")
        noise.noise_dimensions = "4D"
        noise.inputs["W"].default_value = float(appearance.get("seed", 0))
        noise.inputs["Detail"].default_value = 4.0
        links.new(_object_coords(material, float(appearance.get("scale", 30.0))),
                  noise.inputs["Vector"])
        ramp = nodes.new("ShaderNodeValToRGB")
        ramp.color_ramp.elements[0].color = (*rgb, 1.0)
        ramp.color_ramp.elements[1].color = (*appearance.get("rgb2", (1.0, 1.0, 1.0)), 1.0)
        ramp.color_ramp.elements[0].position, ramp.color_ramp.elements[1].position = 0.35, 0.65
        links.new(noise.outputs["Fac"], ramp.inputs["Fac"])
        links.new(ramp.outputs["Color"], bsdf.inputs["Base Color"])
    elif kind == "photo":
        path = Path(photo_dir or ".") / appearance["photo"]
        tex = nodes.new("ShaderNodeTexImage")
        tex.image = bpy.data.images.load(str(path), check_existing=True)
        tex.projection, tex.projection_blend = "BOX", 0.2
        links.new(_object_coords(material, float(appearance.get("scale", 5.0))),
                  tex.inputs["Vector"])
        links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    else:
        raise ValueError(f"appearance kind {kind!r}: expected colour, noise or photo")
    return material


def assign(obj, material) -> None:
    """Make ``material`` the only material of mesh object ``obj``."""
    obj.data.materials.clear()
    obj.data.materials.append(material)
    for poly in obj.data.polygons:
        poly.material_index = 0
