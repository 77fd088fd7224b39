"""matcher: real query sets and protocols, feature learning, search, evaluation and reports.

Import-light on purpose: importing ``matcher`` loads nothing but this docstring (no torch, no
Pillow); each submodule imports what it needs. One sub-package per concern (ARCHITECTURE.md):

* ``matcher.data`` (numpy, h5py, Pillow) -- BOP dataset folders (``bop``), the paper's test sets
  (``protocols``), one BOP instance -> one query row (``query_rows``), homography warps of
  images, masks and depth (``crop_warp``), silhouettes at a pose (``silhouette``), the query-set
  builder (``prepare``), re-cropping of a bank (``recrop``) and their command lines (``cli``);
* ``matcher.nets`` (torch) -- the registry of networks (``models``), the cache-blocked 1x1 head
  (``pointwise``), images as network inputs (``image_input``), checkpoints (``checkpoint``);
* ``matcher.training`` (torch) -- configuration (``config``), (query, nearest template) pairs
  (``pairs``), augmentations (``augment``), losses (``losses``), the loop (``loop``), its
  command line (``cli``);
* ``matcher.search`` (torch, numba) -- Sim / Sim* (``similarity``), the fused numba kernels
  (``kernels``), ``SearchIndex`` (``search_index``), template features into a bank's
  ``/features`` group (``feature_store``), ``matcher.index`` (``cli``);
* ``matcher.engine`` -- the inference engine evaluation and prediction share: model, template
  features and search index (``engine``), ``PoseEstimator`` (``estimator``), pose from a match
  (``pose``);
* ``matcher.evaluation`` -- Acc15 and recognition (``metrics``), VSD (``vsd``), the evaluation
  (``evaluator``, ``evaluate``), input and seen-object checks, report, figures, compare, BOP's
  scores (``bop_metrics``, ``bop_score``) and the command lines (``cli``).

Command lines (thin modules at the top level, calling ``cli.py`` of a sub-package):
``python -m matcher.prepare``, ``matcher.recrop``, ``matcher.train``, ``matcher.index``,
``matcher.eval``, ``matcher.predict``, ``matcher.compare``, ``matcher.bop_score``; they end
through ``template_bank.command.run_command`` (one table of exit codes), and ``matcher.guard``
holds the output guards they share.
"""
