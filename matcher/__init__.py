"""matcher: real query sets, protocols and (later) features, search and evaluation.

Import-light on purpose: importing ``matcher`` loads nothing but this docstring (no torch, no
Pillow); each submodule imports what it needs.

Data side (numpy, h5py, Pillow):

* ``matcher.bop`` -- readers for BOP dataset folders (scene_gt, scene_camera, gt_info, masks,
  RGB, depth, models_info, test target lists);
* ``matcher.protocols`` -- the paper's test sets (LINEMOD splits and seen holdout, O-LM,
  T-LESS BOP'19) as lists of ``(scene_id, im_id, inst_id, obj_id)``;
* ``matcher.crop_images`` -- homography warps of images, masks and depth for crops;
* ``matcher.query_rows`` -- one BOP instance -> one query row;
* ``matcher.ply``, ``matcher.silhouette`` -- model reading and silhouettes at a pose;
* ``matcher.query_camera`` -- the camera a renderer needs to draw a query's GT pose;
* ``python -m matcher.prepare`` -- BOP folder -> query-set bank (see its ``--help``).

Learning side (torch, torchvision, safetensors, tqdm):

* ``matcher.similarity``, ``matcher.losses`` -- Sim / Sim*, InfoNCE, triplet + pairwise;
* ``matcher.models`` -- the registry of networks (``build_model(name, **cfg)``, ``MODELS``);
* ``matcher.data``, ``matcher.augment`` -- (query, nearest template) pairs, augmentations;
* ``matcher.checkpoint`` -- safetensors weights + config JSON + resumable state;
* ``python -m matcher.train`` -- the training loop (single process or torchrun; ``--help``).
"""
