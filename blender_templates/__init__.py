"""blender_templates: render template banks with Blender (Cycles or Workbench).

Renders the templates of "Templates for 3D Object Pose Estimation Revisited" (Nguyen et al.,
CVPR 2022) into the HDF5 bank of ``template_bank``: RGB (sRGB uint8), mask, z-depth (mm),
poses (object-to-camera, OpenCV, mm), K of the stored crop. Works with ``bpy`` from PyPI (5.0)
and inside Blender's own Python (Debian's 3.4 binary). Entry point: ``scripts/render.py``
(:mod:`blender_templates.cli`); parallel shards: :mod:`blender_templates.launch`
(``python -m blender_templates.launch``).

Modules that import ``bpy``: ``scene``, ``camera.apply_*``, ``materials``, ``meshes``,
``builtin``, ``render``. Everything else (config, sources, geometry, plan, inplane, outputs,
exr, job set-up, cli parsing) is numpy only and importable without Blender.
"""

__version__ = "0.1.0"
