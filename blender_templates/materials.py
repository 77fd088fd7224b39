"""Materials of the rendered object: vertex colours, image texture, or plain grey (principled).

As in the reference: LINEMOD meshes carry vertex colours (sRGB bytes in the PLY, linear once in
Blender), T-LESS meshes get a grey 0.4 principled material. Meshes imported with their own
textured materials (OBJ + MTL, glTF) keep them.
"""

from __future__ import annotations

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


def assign(obj, material) -> None:
    """Make ``material`` the only material of mesh object ``obj``."""
    obj.data.materials.clear()
    obj.data.materials.append(material)
    for poly in obj.data.polygons:
        poly.material_index = 0
