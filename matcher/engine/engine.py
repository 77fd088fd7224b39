"""One checkpoint over template banks: its model, the banks' features, the search index.

``Engine`` loads the checkpoint's model once, reads each bank's ``/features`` (computed and
stored first by ``matcher.search.feature_store.index_bank`` when absent, or with ``reindex``
when another checkpoint made them), flattens the banks into a
``matcher.data.template_table.TemplateTable`` and builds a ``matcher.search.SearchIndex`` over
them (an int8 store re-ranks its best 2 from the float16 features on disk; ``coarse_to_fine``
plans a coarse-to-fine search). ``matcher.evaluation.evaluator.Evaluation`` (query sets,
metrics) and ``matcher.engine.estimator.PoseEstimator`` (one crop, prediction) search with it.
"""

from __future__ import annotations

import numpy as np

from matcher.data.template_table import TemplateTable
from matcher.nets.checkpoint import Checkpoint
from matcher.search.coarse_fine import plan_from_poses
from matcher.search.feature_store import index_bank
from matcher.search.query_rotation import check_rotations
from matcher.search.scoring import Scoring, checkpoint_scoring
from matcher.search.search_index import SearchIndex
from template_bank import Bank, FeatureSet


class EngineError(ValueError):
    """A bank or checkpoint the engine cannot search with; the message names the file."""


def default_scoring(checkpoint: Checkpoint) -> Scoring:
    """Sim* at the delta a checkpoint was chosen with (``config.json`` ``search.delta``,
    written by ``scripts/export_frozen.py``), else at the paper's (``matcher.search.scoring``)."""
    try:
        return checkpoint_scoring(checkpoint.config)
    except ValueError as err:
        raise EngineError(f"{checkpoint.spec}: config.json: {err}") from None


def template_features(checkpoint: Checkpoint, device: str, path: str, reindex: bool,
                      progress: bool, precision: str = "float32") -> FeatureSet:
    """The complete features of ``checkpoint`` in the template bank ``path``: as stored, or
    computed first (none yet, an interrupted run of this checkpoint resumed, or ``reindex``
    over another checkpoint's; without it those are refused, naming their checkpoint)."""
    bank = Bank(path)
    if bank.kind != "templates":
        raise EngineError(f"{path}: holds {bank.kind}; --bank needs a template bank")
    if not len(bank):
        raise EngineError(f"{path}: the template bank is empty")
    fs, sha = bank.features, checkpoint.sha256
    if fs is not None and fs.complete and fs.checkpoint_sha256 == sha:
        return fs
    if fs is not None and fs.checkpoint_sha256 != sha and not reindex:
        fs.require(sha)  # raises, naming the checkpoint that made them
    bank.close()
    return index_bank(checkpoint, path, device=device, progress=progress, precision=precision)


def feature_reader(fsets):
    """rows (sorted, unique, of the banks concatenated) -> (maps, masks) read from the files."""
    ends = np.cumsum([fs.shape[0] for fs in fsets])
    starts = ends - [fs.shape[0] for fs in fsets]

    def read(rows: np.ndarray):
        maps, masks = [], []
        for fs, lo, hi in zip(fsets, starts, ends, strict=True):
            sel = rows[(rows >= lo) & (rows < hi)] - lo
            if len(sel):
                maps.append(fs.maps(sel))
                masks.append(fs.masks(sel))
        return np.concatenate(maps), np.concatenate(masks)
    return read


class Engine:
    def __init__(self, checkpoint, bank_paths, *, device: str = "cpu", reindex: bool = False,
                 progress: bool = True, objects=None, unmasked: bool = False,
                 precision: str = "float32", store: str = "bf16", coarse_to_fine: bool = False,
                 query_rotations=(0.0,)):
        """``checkpoint``: a ``matcher.nets.checkpoint.Checkpoint`` (or what resolves to one).
        ``store``: the search's template cells (``SearchIndex``: bf16, int8 or fp32).
        ``coarse_to_fine``: search every object's templates coarse-to-fine
        (``matcher.search.coarse_fine.plan_from_poses``: coarse views at twice the bank's
        view spacing, every 3rd in-plane step, the best 64 refined), else exhaustively.
        ``objects``: the only objects searched (``search_rows``). Image sizes are the caller's
        to check, once, at its entry (``matcher.nets.image_input.check_size``)."""
        self.device = device
        self.rotations = check_rotations(list(query_rotations), "query_rotations")
        self.checkpoint = ck = Checkpoint.resolve(checkpoint)
        self.model = ck.load(device)
        self.sha = ck.sha256
        self.scoring = default_scoring(ck)  # the checkpoint's: what callers start from
        fsets = [template_features(ck, device, str(p), reindex, progress, precision)
                 for p in bank_paths]
        self.templates = TemplateTable.build([Bank(p) for p in bank_paths])
        self.index = self._search_index(fsets, unmasked, store)
        self.plan = None
        if coarse_to_fine and not self.model.is_global:
            t = self.templates
            self.plan = plan_from_poses(t.obj, t.view_dir, t.inplane_deg, inplane_step=3,
                                        view_factor=2)
        self.search_rows = None if objects is None else self.index.rows_of(objects)

    def _search_index(self, fsets, unmasked: bool, store: str) -> SearchIndex:
        maps = np.concatenate([fs.maps() for fs in fsets])
        obj = self.templates.obj
        if self.model.is_global:  # one descriptor per template, no cells
            return SearchIndex(maps[:, :, 0, 0], None, obj, device=self.device, store=store)
        index = SearchIndex(maps, np.concatenate([fs.masks() for fs in fsets]), obj,
                            device=self.device, unmasked=unmasked, store=store)
        if store == "int8":  # the best 2 re-scored from the banks' float16 features
            index.set_rerank(feature_reader(fsets), 2)
        return index
