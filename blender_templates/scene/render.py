"""The render session: one Blender scene per process, one object at a time, one render per pose.

:class:`Renderer` builds the scene once (camera, lights fixed to it, world, engine, EXR output on
a RAM disk), imports an object, and renders poses by moving the camera only, with
``use_persistent_data`` so that Cycles keeps the object's BVH and shaders between renders.
Each render is written to a 32-bit multilayer EXR and parsed by :mod:`blender_templates.scene.exr`
(the 'Render Result' pixels are not readable in background mode).
"""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from dataclasses import dataclass

import bpy
import numpy as np

from posekit.geometry.poses import project, transform
from template_bank import interrupt

from ..config import sampling_plan
from ..errors import InputError, RenderError
from . import camera, meshes
from . import stage as scn
from .exr import read_exr, rgba_depth
from .quiet import quiet_stdout

REGION_MARGIN_PX = 3  # beyond the projected vertices: pixel filter (1.5 px) + rounding


@dataclass
class RawRender:
    """One render, straight from Blender.

    ``rgba``: (H, W, 4) float32, linear scene-referred RGB premultiplied by alpha (= composited
    on black) and alpha = pixel coverage in [0, 1]; row 0 is the top of the image.
    ``depth_m``: (H, W) float32 z-depth along the optical axis in metres (scene units); pixels
    that saw no object hold a huge value (Blender writes 1e10).
    """

    rgba: np.ndarray
    depth_m: np.ndarray


def _ram_dir() -> str:
    """A private folder on the RAM disk for this process's EXR files.

    Named ``blender_templates_<pid>_*``; folders left by processes that died without cleaning
    up (SIGKILL, ``os._exit``) are removed here.
    """
    base = "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None
    root = base or tempfile.gettempdir()
    for name in os.listdir(root):
        parts = name.split("_")
        if name.startswith("blender_templates_") and len(parts) > 3 and parts[2].isdigit():
            try:
                os.kill(int(parts[2]), 0)
            except ProcessLookupError:
                shutil.rmtree(os.path.join(root, name), ignore_errors=True)
            except OSError:
                pass
    return tempfile.mkdtemp(prefix=f"blender_templates_{os.getpid()}_", dir=base)


class Renderer:
    """Scene + engine for one process.

    ``cfg`` is a :func:`config.make_config` dict; ``width`` x ``height`` is the size of the
    stored templates (it picks the automatic sample count and denoiser).
    """

    def __init__(self, cfg: dict, width: int, height: int):
        self.cfg = cfg
        self.scene = scn.new_scene()
        self.camera = scn.add_camera(self.scene)
        self.lights = scn.add_lights(self.scene, self.camera, cfg["lights"],
                                     cfg["light_radius_mm"])
        self._light_roll = 0.0
        scn.set_world(self.scene, cfg["world_grey"])
        self._dir = _ram_dir()
        atexit.register(shutil.rmtree, self._dir, True)
        self._path = os.path.join(self._dir, "render.exr")
        scn.configure_output(self.scene, self._path)
        self.engine_info = {"engine": cfg["engine"], "blender": bpy.app.version_string}
        if cfg["engine"] == "cycles":
            oidn = scn.has_oidn()
            try:
                samples, denoise = sampling_plan(cfg, width, height, oidn,
                                                 hasattr(self.scene.cycles, "use_light_tree"))
            except ValueError as err:
                raise InputError(str(err)) from err
            if not oidn and cfg["denoise"] == "auto" and min(width, height) >= 128:
                scn.warn_once(f"this Blender ({bpy.app.version_string}) has no "
                              f"OpenImageDenoise: rendering {samples} samples per pixel "
                              f"without a denoiser (slower for the same noise)")
            scn.configure_cycles(self.scene, cfg, samples, denoise)
            self.engine_info.update(samples=samples,
                                    denoiser="OpenImageDenoise" if denoise else "none")
        self.loaded: meshes.LoadedObject | None = None
        self.size: tuple[int, int] | None = None
        self.K: np.ndarray | None = None

    # ------------------------------------------------------------------ set-up
    def set_object(self, source, recenter: bool = False) -> meshes.LoadedObject:
        """Replace the current object by ``source`` (a :class:`sources.MeshSource`)."""
        if self.loaded is not None:
            meshes.remove_object(self.loaded)
            self.loaded = None
        with quiet_stdout():
            self.loaded = meshes.load_object(source, self.scene, self.cfg,
                                             recenter or source.recenter)
        if self.cfg["engine"] == "workbench":
            scn.configure_workbench(self.scene, self.cfg, self.loaded.color_type)
        return self.loaded

    def set_intrinsics(self, K: np.ndarray, width: int, height: int) -> None:
        """Camera intrinsics (3, 3) px and image size for the following renders."""
        camera.apply_intrinsics(self.scene, self.camera, K, width, height)
        self.size = (int(height), int(width))
        self.K = np.asarray(K, dtype=np.float64)

    # ------------------------------------------------------------------ render
    def render(self, R_m2c: np.ndarray, t_m2c: np.ndarray, light_roll_deg: float = 0.0
               ) -> RawRender:
        """Render the object at pose (R_m2c (3, 3), t_m2c (3,) mm), OpenCV camera.

        ``light_roll_deg``: the pose is a base view rolled by this in-plane angle; the light rig
        rolls with it (lights fixed to the base view's camera), so the image equals the base
        render rotated by that angle (``--inplane render`` uses it; 0 = camera-fixed lights).
        """
        if self.loaded is None or self.size is None:
            raise RenderError("Renderer.render: call set_object() and set_intrinsics() first")
        camera.apply_pose(self.camera, R_m2c, t_m2c)
        if light_roll_deg != self._light_roll:
            scn.place_lights(self.lights, self.cfg["lights"], light_roll_deg)
            self._light_roll = light_roll_deg
        if self.cfg["render_region"]:
            self.set_region(R_m2c, t_m2c)
        channels = self.render_scene(self.loaded.source.label)
        rgba, depth = rgba_depth(channels)
        if rgba.shape[:2] != self.size:
            raise RenderError(f"render is {rgba.shape[:2]}, expected {self.size}")
        return RawRender(rgba=rgba, depth_m=depth)

    def render_scene(self, what: str) -> dict[str, np.ndarray]:
        """Render the scene as it is now; the EXR channels by name (``what`` names it in errors)."""
        try:
            os.unlink(self._path)
        except FileNotFoundError:
            pass
        try:
            # deferred: Ctrl-C raised inside Cycles' Python callbacks can crash Blender
            with interrupt.deferred(), quiet_stdout():
                bpy.ops.render.render(write_still=True)
        except RuntimeError as err:
            raise RenderError(f"Blender failed to render {what}: {err}") from err
        if not os.path.exists(self._path):
            raise RenderError(f"Blender wrote no image for {what} (expected {self._path})")
        return read_exr(self._path)

    def set_region(self, R_m2c: np.ndarray, t_m2c: np.ndarray) -> None:
        """Render only the projected bounding box of the mesh (+ margin); the rest stays 0.

        Exact: pixels are rendered independently, and every pixel the object can cover is
        inside the box. Blender's border is in [0, 1] fractions with y measured from the bottom.
        """
        h, w = self.size
        render = self.scene.render
        X = transform(R_m2c, t_m2c, self.loaded.vertices_mm)
        front = X[:, 2] > 1e-6
        if not front.all():  # the camera is inside the object's extent: render everything
            render.use_border = False
            return
        uv = project(self.K, X)
        x0, y0 = np.floor(uv.min(axis=0) - REGION_MARGIN_PX)
        x1, y1 = np.ceil(uv.max(axis=0) + REGION_MARGIN_PX)
        x0, y0 = max(int(x0), 0), max(int(y0), 0)
        x1, y1 = min(int(x1), w - 1), min(int(y1), h - 1)
        if x1 < x0 or y1 < y0:  # nothing in view; render it all so that the empty mask shows
            render.use_border = False
            return
        render.use_border, render.use_crop_to_border = True, False
        render.border_min_x, render.border_max_x = x0 / w, (x1 + 1) / w
        render.border_min_y, render.border_max_y = (h - 1 - y1) / h, (h - y0) / h

    def close(self) -> None:
        """Remove the RAM-disk folder (the Blender session itself lives until exit)."""
        shutil.rmtree(self._dir, ignore_errors=True)
