"""posekit: the shared kernel of the project, numpy only (Blender's own Python included).

What the renderer, the bank contract and the matcher all need, once:

* ``posekit.geometry``: ``poses`` (transforms, projection, look-at), ``sphere`` (viewpoint sets,
  ``nearest_view``), ``crops`` (the virtual-box and bounding-box crop cameras), ``pose_error``
  (view directions, symmetric view and rotation errors, the one ``angle_deg``), ``symmetry``
  (the check of BOP-form object symmetries);
* ``posekit.bop``: BOP's file formats, one reader per format (``io``: PLY meshes,
  ``models_info.json``, scene files) and their writers (``write``);
* ``posekit.datasets``: the dataset definitions and object sets, shipped as package data;
* ``posekit.config_merge``: the one config layering (defaults, file, ``key=value``).

It imports nothing of the project's other packages; ``template_bank`` (the HDF5 contract),
``blender_templates`` and ``matcher`` build on it.
"""
