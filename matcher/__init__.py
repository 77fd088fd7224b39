"""matcher: real query sets and protocols, feature learning, search, evaluation and reports.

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
* ``matcher.pointwise`` -- the cache-blocked 1x1 head of the local networks;
* ``python -m matcher.train`` -- the training loop (single process or torchrun; ``--help``).

Search and evaluation (torch, numba, Pillow):

* ``python -m matcher.index`` -- template features into a bank's ``/features`` group;
* ``matcher.search``, ``matcher.search_kernels`` -- ``SearchIndex``: top-k by Sim* / Sim /
  cosine (fused numba kernel over a bf16 cell store on CPU; torch on CUDA);
* ``matcher.pose`` -- rotation from the template, translation by projective distance;
* ``matcher.metrics``, ``matcher.vsd`` -- Acc15, symmetric view error, recognition, VSD;
* ``matcher.evaluate``, ``python -m matcher.eval`` -- the evaluation and its report
  (``matcher.report``, ``matcher.figures``); ``python -m matcher.compare`` -- report tables;
* ``matcher.estimator`` -- ``PoseEstimator``: pose hypotheses for one image crop.
"""
