"""matcher: real query sets and protocols, feature learning, search, evaluation and reports.

Import-light on purpose: importing ``matcher`` loads nothing but this docstring (no torch, no
Pillow); each submodule imports what it needs. One sub-package per concern (ARCHITECTURE.md):

* ``matcher.data`` (numpy, h5py, Pillow) -- BOP dataset folders (``bop``), the paper's test sets
  (``protocols``), one BOP instance -> one query row (``query_rows``), homography warps of
  images, masks and depth (``crop_warp``), silhouettes at a pose (``silhouette``), the query-set
  builder (``prepare``) and re-cropping of a bank (``recrop``);
* ``matcher.nets`` (torch) -- the registry of networks (``models``), the cache-blocked 1x1 head
  (``pointwise``), images as network inputs (``image_input``), checkpoints (``checkpoint``);
* ``matcher.training`` (torch) -- configuration (``config``), (query, nearest template) pairs
  (``pairs``), augmentations (``augment``), losses (``losses``), the loop (``loop``);
* ``matcher.search`` (torch, numba) -- Sim / Sim* (``similarity``), the fused numba kernels
  (``kernels``), ``SearchIndex`` (``search_index``), template features into a bank's
  ``/features`` group (``feature_store``);
* ``matcher.evaluation`` -- pose from a match (``pose``), Acc15 and recognition (``metrics``),
  VSD (``vsd``), the evaluation (``evaluator``), its command line (``eval_cli``), input and
  seen-object checks, report, figures, compare, and ``PoseEstimator`` (``estimator``).

Command lines (thin modules at the top level): ``python -m matcher.prepare``, ``matcher.recrop``,
``matcher.train``, ``matcher.index``, ``matcher.eval``, ``matcher.compare``; ``matcher.guard``
holds the exit codes and output guards they share.
"""
