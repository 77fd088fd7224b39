"""Randomized query scenes in Blender: distractor pool, random lights, world / HDRI, material
perturbation of the target, and the two renders of a scene (target alone, full scene).

The target object stays at the world origin with the identity transform (world frame = object
frame, as for templates); the camera is the crop camera. Distractors are procedural shapes
(``procedural.py``; kinds ``distractor_kinds`` of the query config, seeds 500+, see
``config.distractor_pool``) created once per job and moved, scaled, recoloured and shown or
hidden per scene, so that no mesh is created per scene.
"""

from __future__ import annotations

import bpy
import mathutils
import numpy as np

from ..objects import procedural
from ..scene.camera import MM_TO_SCENE, apply_pose
from ..scene.quiet import quiet_stdout
from .config import DEFAULT_DISTRACTOR_KINDS, distractor_pool

TARGET_PASS_INDEX = 1  # meshes.load_object sets it; distractors get 2, 3, ...


def _mix_node(material):
    """A colour multiply node (Blender 3.4 and 5.0 both have ShaderNodeHueSaturation)."""
    return material.node_tree.nodes.new("ShaderNodeHueSaturation")


def _pose(d, location_mm, quat_wxyz, radius_mm: float) -> None:
    """Move a distractor (``d.obj``, its own radius ``d.radius_mm``) to a placement: location
    in mm, rotation as a wxyz quaternion, scaled to ``radius_mm``."""
    d.obj.location = [float(c) * MM_TO_SCENE for c in location_mm]
    d.obj.rotation_mode = "QUATERNION"
    d.obj.rotation_quaternion = mathutils.Quaternion([float(q) for q in quat_wxyz])
    s = float(radius_mm) / d.radius_mm
    d.obj.scale = (s, s, s)


class Distractor:
    def __init__(self, scene, index: int, kind: str, seed: int):
        self.kind = kind
        v, f, _ = procedural.make(kind, seed)
        v = v * MM_TO_SCENE
        mesh = bpy.data.meshes.new(f"Distractor{index}")
        mesh.from_pydata(v.tolist(), [], f.tolist())
        mesh.update()
        self.radius_mm = float(np.linalg.norm(v, axis=1).max()) / MM_TO_SCENE
        self.obj = bpy.data.objects.new(f"Distractor{index}", mesh)
        self.obj.pass_index = 2 + index
        scene.collection.objects.link(self.obj)
        mat = bpy.data.materials.new(f"DistractorMat{index}")
        if bpy.app.version < (5, 0, 0):
            mat.use_nodes = True
        nodes = mat.node_tree.nodes
        self.bsdf = next(n for n in nodes if n.type == "BSDF_PRINCIPLED")
        self.checker = nodes.new("ShaderNodeTexChecker")
        mat.node_tree.links.new(self.checker.outputs["Color"], self.bsdf.inputs["Base Color"])
        mesh.materials.append(mat)
        self.obj.hide_render = True

    def place(self, location_mm, quat_wxyz, radius_mm: float, rng: np.random.Generator):
        _pose(self, location_mm, quat_wxyz, radius_mm)
        c1, c2 = rng.uniform(0.02, 0.9, 3), rng.uniform(0.02, 0.9, 3)
        self.checker.inputs["Color1"].default_value = (*c1, 1.0)
        self.checker.inputs["Color2"].default_value = (*c2, 1.0)
        self.checker.inputs["Scale"].default_value = float(rng.uniform(0.5, 12.0))
        self.bsdf.inputs["Roughness"].default_value = float(rng.uniform(0.2, 1.0))
        self.bsdf.inputs["Metallic"].default_value = float(rng.uniform(0, 0.6)
                                                           if rng.random() < 0.3 else 0.0)
        self.obj.hide_render = False


class MeshDistractor:
    """Another object of the job as a distractor: its own mesh and materials, re-centred,
    scaled to the placement's radius (no recolouring: it looks as it does as a target)."""

    def __init__(self, scene, index: int, source, cfg: dict):
        from ..scene import meshes

        self.kind, self.obj_id = f"mesh:{source.name}", source.obj_id
        loaded = meshes.load_object(source, scene, cfg, recenter=True)
        self.obj = loaded.obj
        self.obj.pass_index = 2 + index
        self.radius_mm = float(np.linalg.norm(loaded.vertices_mm, axis=1).max())
        self.obj.hide_render = True

    def place(self, location_mm, quat_wxyz, radius_mm: float, rng: np.random.Generator):
        _pose(self, location_mm, quat_wxyz, radius_mm)
        self.obj.hide_render = False


class QueryScene:
    """Scene randomization on top of a :class:`render.Renderer` (its scene, camera, object)."""

    def __init__(self, renderer, pool: int | list[tuple[str, int]], max_lights: int,
                 mesh_sources: list | None = None):
        """``pool``: (kind, seed) of each distractor (``config.distractor_pool``), or a pool
        size for the default kinds."""
        if isinstance(pool, int):
            pool = distractor_pool({"pool_size": pool, "distractor_kinds":
                                    DEFAULT_DISTRACTOR_KINDS})
        self.r = renderer
        scene = renderer.scene
        for light in renderer.lights:  # template lights (fixed to the camera) are not used
            light.hide_render = True
        if mesh_sources:  # other objects as clutter (query config distractor_meshes)
            with quiet_stdout():
                self.pool = [MeshDistractor(scene, i, src, renderer.cfg)
                             for i, src in enumerate(mesh_sources)]
        else:
            self.pool = [Distractor(scene, i, kind, seed) for i, (kind, seed) in enumerate(pool)]
        self.lights = []
        for i in range(max_lights):
            data = bpy.data.lights.new(f"QueryLight{i}", type="POINT")
            obj = bpy.data.objects.new(f"QueryLight{i}", data)
            scene.collection.objects.link(obj)
            obj.hide_render = True
            self.lights.append(obj)
        world = scene.world
        nodes = world.node_tree.nodes
        self.background = next(n for n in nodes if n.type == "BACKGROUND")
        self.env = nodes.new("ShaderNodeTexEnvironment")
        self.world = world
        if hasattr(world, "cycles") and hasattr(world.cycles, "sampling_method"):
            # a small importance map: rebuilt for every scene (new HDRI / rotation)
            world.cycles.sampling_method = "MANUAL"
            world.cycles.sample_map_resolution = 64
        self._env_link = None
        self._hdris: dict[str, object] = {}
        self._perturb: list[tuple] = []
        self.samples = int(scene.cycles.samples) if scene.render.engine == "CYCLES" else 0
        self.denoise = bool(scene.cycles.use_denoising) if self.samples else False
        scene.view_layers[0].use_pass_object_index = True

    # ------------------------------------------------------------------ target
    def prepare_target(self) -> None:
        """Insert a hue / saturation / value node before the base colour of each material of
        the current target, for per-scene material perturbation."""
        self._perturb = []
        for mat in self.r.loaded.obj.data.materials:
            if mat is None or mat.node_tree is None:
                continue
            bsdf = next((n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED"), None)
            if bsdf is None:
                continue
            node = _mix_node(mat)
            base = bsdf.inputs["Base Color"]
            if base.links:
                mat.node_tree.links.new(base.links[0].from_socket, node.inputs["Color"])
            else:
                node.inputs["Color"].default_value = tuple(base.default_value)
            mat.node_tree.links.new(node.outputs["Color"], base)
            rough = float(bsdf.inputs["Roughness"].default_value)
            self._perturb.append((node, bsdf, rough))

    def perturb_target(self, p: dict) -> None:
        for node, bsdf, rough in self._perturb:
            node.inputs["Hue"].default_value = 0.5 + float(p["hue"])
            node.inputs["Saturation"].default_value = float(p["saturation"])
            node.inputs["Value"].default_value = float(p["value"])
            bsdf.inputs["Roughness"].default_value = float(np.clip(rough + p["roughness"],
                                                                   0.05, 1.0))

    def eligible(self, target_obj_id: int) -> list[int] | None:
        """Pool entries that may be drawn for this target: all, or with mesh distractors every
        object but the target itself."""
        if not self.pool or not isinstance(self.pool[0], MeshDistractor):
            return None
        return [i for i, d in enumerate(self.pool) if d.obj_id != target_obj_id]

    # ------------------------------------------------------------------ scene
    def set_distractors(self, placements: list[dict], rng: np.random.Generator) -> None:
        for d in self.pool:
            d.obj.hide_render = True
        for spec in placements:
            self.pool[spec["pool"]].place(spec["location_mm"], spec["quat"], spec["radius_mm"],
                                          rng)

    def set_lights(self, lights: list[dict]) -> None:
        for obj in self.lights:
            obj.hide_render = True
        for obj, spec in zip(self.lights, lights, strict=False):
            obj.location = [float(c) * MM_TO_SCENE for c in spec["location_mm"]]
            obj.data.energy = float(spec["energy_w"])
            obj.data.color = [float(c) for c in spec["colour"]]
            obj.data.shadow_soft_size = float(spec["radius_mm"]) * MM_TO_SCENE
            obj.hide_render = False

    def set_world(self, colour, strength: float, hdri: str | None = None,
                  hdri_rotation_deg: float = 0.0) -> None:
        links = self.world.node_tree.links
        if self._env_link is not None:
            links.remove(self._env_link)
            self._env_link = None
        if hdri:
            image = self._hdris.get(hdri)
            if image is None:
                image = bpy.data.images.load(hdri, check_existing=True)
                self._hdris[hdri] = image
            self.env.image = image
            self._env_link = links.new(self.env.outputs["Color"],
                                       self.background.inputs["Color"])
            self.world.node_tree.nodes.active = self.env
            mapping = self.env.texture_mapping
            mapping.rotation[2] = float(np.deg2rad(hdri_rotation_deg))
        else:
            self.background.inputs["Color"].default_value = (*[float(c) for c in colour], 1.0)
        self.background.inputs["Strength"].default_value = float(strength)

    # ------------------------------------------------------------------ render
    def _render(self) -> dict:
        return self.r.render_scene(f"a query scene of {self.r.loaded.source.label}")

    def render_target(self, R, t, mask_samples: int) -> dict:
        """The target alone (distractors hidden), transparent film, only its projected box."""
        scene = self.r.scene
        hidden = [d.obj for d in self.pool if not d.obj.hide_render]
        for obj in hidden:
            obj.hide_render = True
        apply_pose(self.r.camera, R, t)
        scene.render.film_transparent = True
        if self.samples:
            scene.cycles.samples = int(mask_samples)
            scene.cycles.use_denoising = False
        self.r.set_region(R, t)
        try:
            return self._render()
        finally:
            for obj in hidden:
                obj.hide_render = False

    def render_full(self, R, t, transparent: bool) -> dict:
        scene = self.r.scene
        apply_pose(self.r.camera, R, t)
        scene.render.film_transparent = bool(transparent)
        if self.samples:
            scene.cycles.samples = self.samples
            scene.cycles.use_denoising = self.denoise
        scene.render.use_border = False
        return self._render()
