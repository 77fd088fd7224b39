"""Import one object into the Blender scene, check it, convert it to the scene's metres.

The object frame is the mesh file's frame (BOP models are already centred on their bounding
box); ``recenter=True`` (``--recenter``) moves the bounding-box centre to the origin, which is
what the reference did for every mesh, and changes the object frame, so use it only for meshes
whose origin is far from the object. Importers: PLY ``wm.ply_import`` (Blender >= 3.6) or the
legacy ``import_mesh.ply`` (3.4), OBJ ``wm.obj_import``, STL ``wm.stl_import`` (>= 4.1) or
``import_mesh.stl``, glTF ``import_scene.gltf`` (glTF is Y-up by its spec; the importer turns
it Z-up, and that Z-up frame is the object frame). OBJ / PLY / STL keep the file's axes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import bpy
import mathutils
import numpy as np

from template_bank import ObjectInfo, interrupt
from template_bank.h5util import sha256_file

from ..errors import InputError
from ..objects import builtin
from ..objects.geometry import diameter
from ..objects.mesh_source import MeshSource
from ..objects.sources import UNIT_TO_MM, non_finite_vertices, ply_texture_file, resolve_units
from ..photos import pool_photos
from . import materials
from .camera import MM_TO_SCENE

MIN_SIZE_MM = 1e-3  # a bounding box thinner than this in every direction is degenerate


@dataclass
class LoadedObject:
    """An object in the scene: the Blender object, its vertices (V, 3) float64 mm in the object
    frame, its bank metadata and the Workbench colour source ("VERTEX", "TEXTURE", "MATERIAL")."""

    source: MeshSource
    obj: object
    vertices_mm: np.ndarray
    info: ObjectInfo
    color_type: str


def _op_exists(module: str, name: str) -> bool:
    return name in dir(getattr(bpy.ops, module))


def _enable_addon(name: str) -> None:
    import addon_utils

    try:
        addon_utils.enable(name, default_set=True)
    except Exception:  # noqa: BLE001 - absent addon: the op check below reports it
        pass


def _run_importer(path: Path) -> None:
    suffix, fp = path.suffix.lower(), str(path)
    if suffix == ".ply":
        if _op_exists("wm", "ply_import"):
            result = bpy.ops.wm.ply_import(filepath=fp, import_colors="SRGB")
        else:
            _enable_addon("io_mesh_ply")
            result = bpy.ops.import_mesh.ply(filepath=fp)
    elif suffix == ".obj":
        result = bpy.ops.wm.obj_import(filepath=fp, forward_axis="Y", up_axis="Z")
    elif suffix == ".stl":
        if _op_exists("wm", "stl_import"):
            result = bpy.ops.wm.stl_import(filepath=fp, forward_axis="Y", up_axis="Z")
        else:
            _enable_addon("io_mesh_stl")
            result = bpy.ops.import_mesh.stl(filepath=fp, axis_forward="Y", axis_up="Z")
    else:
        _enable_addon("io_scene_gltf2")
        result = bpy.ops.import_scene.gltf(filepath=fp)
    if "FINISHED" not in result:
        raise RuntimeError(f"importer returned {result}")


def _import(source: MeshSource, scene):
    """Run the importer; returns the imported mesh objects (other imported objects removed)."""
    before = set(bpy.data.objects)
    try:
        with interrupt.deferred():  # importers call back into Python from C, as renders do
            _run_importer(source.path)
    except (RuntimeError, ValueError, TypeError, KeyError) as err:
        raise InputError(f"{source.label}: the importer could not read the file "
                         f"({str(err).strip().splitlines()[-1] if str(err).strip() else err})"
                         ) from err
    new = [o for o in bpy.data.objects if o not in before]
    meshes = [o for o in new if o.type == "MESH"]
    for o in new:
        if o.type != "MESH":
            bpy.data.objects.remove(o, do_unlink=True)
    if not meshes:
        raise InputError(f"{source.label}: the file holds no mesh (empty or not a mesh file)")
    return meshes


def _join(meshes: list, scene):
    """One mesh object with identity transform whose vertices are in the file's frame."""
    for o in meshes:
        o.data = o.data.copy() if o.data.users > 1 else o.data
        o.data.transform(o.matrix_world)
        o.parent = None
        o.matrix_world = mathutils.Matrix.Identity(4)
    if len(meshes) == 1:
        return meshes[0]
    layer = bpy.context.view_layer
    for o in layer.objects:
        o.select_set(o in meshes)
    layer.objects.active = meshes[0]
    bpy.ops.object.join()
    return layer.objects.active


def _vertices(mesh) -> np.ndarray:
    co = np.empty(len(mesh.vertices) * 3, np.float32)
    mesh.vertices.foreach_get("co", co)
    return co.reshape(-1, 3).astype(np.float64)


def _check_geometry(source: MeshSource, mesh, v: np.ndarray) -> None:
    if len(v) == 0 or len(mesh.polygons) == 0:
        raise InputError(f"{source.label}: empty mesh ({len(v)} vertices, "
                         f"{len(mesh.polygons)} faces)")
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        raise InputError(f"{source.label}: {int(bad.sum())} vertices with NaN or inf "
                         f"coordinates (first: vertex {int(np.argmax(bad))})")
    extent = v.max(axis=0) - v.min(axis=0)
    area = np.empty(len(mesh.polygons), np.float32)
    mesh.polygons.foreach_get("area", area)
    if np.sort(extent)[-2] <= 0 or not float(area.sum()) > 0:
        raise InputError(f"{source.label}: degenerate mesh (bounding box {extent.tolist()} file "
                         f"units, total face area {float(area.sum()):.3g}): nothing to render")


def photo_folder(name: str, label: str) -> Path:
    """The folder of the packaged training-pool photo ``name`` (appearance kind "photo")."""
    for p in pool_photos("train"):
        if p.name == name:
            return p.parent
    raise InputError(f"{label}: appearance photo {name!r} is not a packaged training-pool "
                     f"photo (blender_templates.photos)")


def _material(source: MeshSource, obj, cfg: dict) -> str:
    """Pick and assign the material; returns the Workbench colour type."""
    mesh = obj.data
    rough = cfg["roughness"]
    if source.appearance:  # a training object's randomized appearance replaces the file's
        photo_dir = None
        if source.appearance.get("kind") == "photo":
            photo_dir = photo_folder(source.appearance["photo"], source.label)
        materials.assign(obj, materials.appearance_material(f"{source.name}_look",
                                                            source.appearance, photo_dir))
        return "MATERIAL"
    texture = ply_texture_file(source.path) if source.path is not None else None
    if texture is not None:
        if not texture.is_file():
            raise InputError(f"{source.label}: missing texture {texture} (named in the PLY "
                             f"header)")
        if not mesh.uv_layers:
            raise InputError(f"{source.label}: the PLY names texture {texture.name} but has no "
                             f"texture coordinates")
        image = bpy.data.images.load(str(texture), check_existing=True)
        materials.assign(obj, materials.image_material(f"{source.name}_tex", image,
                                                       mesh.uv_layers[0].name, rough))
        return "TEXTURE"
    images = [n.image for m in mesh.materials if m is not None and m.node_tree is not None
              for n in m.node_tree.nodes if n.type == "TEX_IMAGE" and n.image is not None]
    for image in images:
        if image.source == "FILE" and not image.packed_file and not image.has_data:
            image.reload()
            if not image.has_data and not Path(bpy.path.abspath(image.filepath)).is_file():
                raise InputError(f"{source.label}: missing texture {image.filepath!r} (named "
                                 f"by the mesh's material)")
    if images and mesh.uv_layers:
        return "TEXTURE"  # keep the importer's textured material
    if len(mesh.color_attributes):
        name = (mesh.color_attributes.active_color or mesh.color_attributes[0]).name
        materials.assign(obj, materials.vertex_colour_material(f"{source.name}_vc", name, rough))
        return "VERTEX"
    materials.assign(obj, materials.grey_material(f"{source.name}_grey", cfg["grey"], rough))
    return "MATERIAL"


def _shade_smooth(mesh) -> None:
    flags = np.ones(len(mesh.polygons), bool)
    mesh.polygons.foreach_set("use_smooth", flags)
    mesh.update()


def load_object(source: MeshSource, scene, cfg: dict, recenter: bool = False) -> LoadedObject:
    """Import ``source`` into ``scene`` at the origin; check it; scale it to metres.

    Raises :class:`InputError` for unreadable, empty, degenerate or NaN meshes, implausible
    units and missing textures, naming the object.
    """
    if source.builtin is not None:
        obj, digest = builtin.create(source.builtin, scene)
    else:
        bad = non_finite_vertices(source.path)
        if bad:
            raise InputError(f"{source.label}: {bad} vertices with NaN or inf coordinates in "
                             f"the file")
        obj = _join(_import(source, scene), scene)
        digest = sha256_file(source.path)
    mesh = obj.data
    v = _vertices(mesh)
    _check_geometry(source, mesh, v)
    if source.mm_per_unit and not source.builtin:  # an explicit scale (training objects)
        unit, mm_per_unit = f"{source.mm_per_unit:g} mm", float(source.mm_per_unit)
    else:
        unit = "mm" if source.builtin else resolve_units(source, diameter(v))
        mm_per_unit = UNIT_TO_MM[unit]
    v_mm = v * mm_per_unit
    centre = (v_mm.min(axis=0) + v_mm.max(axis=0)) / 2.0 if recenter else np.zeros(3)
    v_mm = v_mm - centre
    scale = mm_per_unit * MM_TO_SCENE
    mesh.transform(mathutils.Matrix.Translation((-centre * MM_TO_SCENE).tolist())
                   @ mathutils.Matrix.Scale(scale, 4))
    if source.path is None or source.path.suffix.lower() in (".ply", ".obj"):
        _shade_smooth(mesh)
    color_type = "VERTEX" if source.builtin else _material(source, obj, cfg)
    if source.builtin:
        materials.assign(obj, materials.vertex_colour_material(
            f"{source.name}_vc", builtin.COLOUR_ATTRIBUTE, cfg["roughness"]))
    diam = float(source.info.get("diameter") or diameter(v_mm))
    info = ObjectInfo(source.obj_id, source.name, diam, source.symmetry or builtin.symmetry(
        source.builtin), digest, unit)
    obj.pass_index = 1
    return LoadedObject(source, obj, v_mm, info, color_type)


def remove_object(loaded: LoadedObject) -> None:
    """Delete the object and its mesh and materials (the next object replaces it)."""
    mesh, mats = loaded.obj.data, list(loaded.obj.data.materials)
    bpy.data.objects.remove(loaded.obj, do_unlink=True)
    if mesh.users == 0:
        bpy.data.meshes.remove(mesh)
    for m in mats:
        if m is not None and m.users == 0:
            bpy.data.materials.remove(m)
