"""The Blender scene: a fresh empty scene in metres, a camera with three lights fixed to it, a
dark grey world, the render engine (Cycles or Workbench) and the EXR output read back by
:mod:`blender_templates.scene.render`.

Works with Blender 3.4 (Debian's binary) and 5.0 (``bpy`` from PyPI); the differences handled
here are the EXR output settings (5.0 has ``media_type`` and writes multilayer EXR as multi-part)
and the denoiser (Debian's build has no OpenImageDenoise).
"""

from __future__ import annotations

import sys

import bpy
import numpy as np

from .camera import MM_TO_SCENE

EXR_PASSES = ("Combined", "Depth")  # RGBA (linear, premultiplied) and z-depth (m)
_warned: set[str] = set()


def warn_once(message: str) -> None:
    """Print ``message`` to stderr the first time it is seen in this process."""
    if message not in _warned:
        _warned.add(message)
        print(f"warning: {message}", file=sys.stderr)


def new_scene():
    """Reset Blender to an empty scene (factory settings, no startup cube) in metres."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.unit_settings.system = "METRIC"
    scene.unit_settings.scale_length = 1.0
    return scene


def add_camera(scene):
    """A perspective camera, made the scene camera; intrinsics come from ``camera.apply_*``."""
    data = bpy.data.cameras.new("TemplateCamera")
    cam = bpy.data.objects.new("TemplateCamera", data)
    scene.collection.objects.link(cam)
    scene.camera = cam
    return cam


def add_lights(scene, camera, lights: list[dict], radius_mm: float) -> list:
    """Point lights parented to ``camera`` at fixed positions in its frame.

    ``lights`` holds ``{"position_mm": [x, y, z], "energy_w": W}`` in the OpenCV camera frame
    (x right, y down, z forward); :func:`place_lights` sets their positions.
    """
    objects = []
    for i, light in enumerate(lights):
        data = bpy.data.lights.new(f"TemplateLight{i}", type="POINT")
        data.energy = float(light["energy_w"])
        data.shadow_soft_size = float(radius_mm) * MM_TO_SCENE
        obj = bpy.data.objects.new(f"TemplateLight{i}", data)
        scene.collection.objects.link(obj)
        obj.parent = camera
        objects.append(obj)
    place_lights(objects, lights, 0.0)
    return objects


def place_lights(objects: list, lights: list[dict], roll_deg: float) -> None:
    """Put the lights at their camera-frame positions rolled by ``roll_deg`` about the optical
    axis: ``p = Rz(-roll) @ position_mm`` (OpenCV camera frame), i.e. fixed in the frame of the
    camera *before* an in-plane roll of ``roll_deg`` (see ``inplane``). Blender's camera frame
    is (x, -y, -z) of OpenCV's; positions are converted to metres.
    """
    a = np.deg2rad(-float(roll_deg))
    c, s = np.cos(a), np.sin(a)
    for obj, light in zip(objects, lights, strict=True):
        x, y, z = (float(v) * MM_TO_SCENE for v in light["position_mm"])
        x, y = c * x - s * y, s * x + c * y
        obj.location = (x, -y, -z)


def set_world(scene, grey: float) -> None:
    """Uniform world colour ``grey`` (linear); the film is transparent, so it only lights."""
    world = bpy.data.worlds.new("TemplateWorld")
    scene.world = world
    if bpy.app.version < (5, 0, 0):  # 5.0 always uses nodes and deprecates the flag
        world.use_nodes = True
    background = next(n for n in world.node_tree.nodes if n.type == "BACKGROUND")
    background.inputs["Color"].default_value = (grey, grey, grey, 1.0)
    background.inputs["Strength"].default_value = 1.0
    world.color = (grey, grey, grey)  # Workbench's world colour


def has_oidn() -> bool:
    """Whether this Blender's Cycles was built with OpenImageDenoise (Debian's is not)."""
    try:
        import _cycles

        return bool(getattr(_cycles, "with_openimagedenoise", False))
    except ImportError:
        return False


def configure_cycles(scene, cfg: dict, samples: int, denoise: bool) -> None:
    """Cycles on the CPU with ``samples`` per pixel, the config's light paths, and OIDN when
    ``denoise`` (see :func:`config.sampling_plan`)."""
    scene.render.engine = "CYCLES"
    cycles = scene.cycles
    cycles.device = "CPU"
    cycles.samples = int(samples)
    cycles.use_adaptive_sampling = cfg["adaptive_threshold"] > 0  # 0: every pixel gets all
    cycles.adaptive_threshold = float(cfg["adaptive_threshold"])
    cycles.adaptive_min_samples = int(cfg["adaptive_min_samples"])
    cycles.seed = int(cfg["seed"])
    cycles.max_bounces = int(cfg["max_bounces"])
    cycles.diffuse_bounces = int(cfg["diffuse_bounces"])
    cycles.glossy_bounces = int(cfg["glossy_bounces"])
    cycles.transmission_bounces = int(cfg["transmission_bounces"])
    cycles.transparent_max_bounces = int(cfg["transparent_bounces"])
    cycles.caustics_reflective = cycles.caustics_refractive = False
    cycles.filter_width = float(cfg["pixel_filter_px"])
    if hasattr(cycles, "use_light_tree"):
        # Blender >= 3.5: picks the light per shading point by importance; with 3 lights this
        # roughly halves the noise of light selection (benchmarks/render.py).
        cycles.use_light_tree = True
    scene.render.threads_mode = "FIXED" if cfg["threads"] else "AUTO"
    if cfg["threads"]:
        scene.render.threads = int(cfg["threads"])
    if hasattr(cycles, "use_auto_tile"):
        cycles.use_auto_tile = False  # templates are small: one tile
    cycles.use_denoising = bool(denoise)
    if denoise:
        cycles.denoiser = "OPENIMAGEDENOISE"
        cycles.denoising_input_passes = "RGB_ALBEDO_NORMAL"
        # Prefiltering the albedo / normal passes costs more than it gains at template sizes.
        cycles.denoising_prefilter = "NONE"
        if hasattr(cycles, "denoising_quality"):  # Blender >= 4.1
            cycles.denoising_quality = cfg["denoise_quality"]


def configure_workbench(scene, cfg: dict, color_type: str) -> None:
    """Workbench (rasterised, studio lighting) as a fast preview; needs an OpenGL/EGL context.

    ``color_type``: "VERTEX" (colour attribute), "TEXTURE" or "MATERIAL" (base colour).
    """
    scene.render.engine = "BLENDER_WORKBENCH"
    shading = scene.display.shading
    shading.light = "STUDIO"
    shading.color_type = color_type
    shading.show_specular_highlight = True
    shading.show_shadows = False
    shading.show_cavity = False
    scene.display.render_aa = cfg["workbench_aa"]


def configure_output(scene, path: str) -> None:
    """Write Combined (RGBA, premultiplied, linear) and Depth as a 32-bit float multilayer EXR.

    The film is transparent, so RGB is composited on black; colour management is left to the
    reader (linear -> sRGB in numpy), the view transform is set to Standard regardless.
    """
    render = scene.render
    render.film_transparent = True
    render.use_persistent_data = True  # keep BVH and shaders between renders of one object
    render.filepath = path
    render.use_file_extension = False
    render.use_overwrite = True
    render.use_compositing = False
    render.use_sequencer = False
    settings = render.image_settings
    if hasattr(settings, "media_type"):  # Blender >= 5.0
        settings.media_type = "MULTI_LAYER_IMAGE"
    settings.file_format = "OPEN_EXR_MULTILAYER"
    settings.color_depth = "32"
    settings.exr_codec = "NONE"  # RAM disk: no point compressing
    if hasattr(settings, "use_exr_interleave"):
        # Blender 5.0 fails to write multi-part EXR when pixel_aspect != 1 (fx != fy, e.g. the
        # LINEMOD K): "Error writing render result". The legacy single-part layout works.
        settings.use_exr_interleave = True
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    layer = scene.view_layers[0]
    layer.use_pass_combined = True
    layer.use_pass_z = True
