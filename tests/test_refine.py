"""PnP refinement (``matcher.refine``): known answers on a real Cycles bank (a template refined
from its neighbour's pose lands near its own pose; refined from its own pose it stays), the
fallback, the config's refusals, and ``matcher.eval --refine --models`` end to end on full-frame
scenes prepared from a BOP folder (the refined variant, its medians and BOP's AR in
``metrics.json``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from test_render_util import ROOT, needs_bpy, run_render

torch = pytest.importorskip("torch")
pytest.importorskip("cv2")

from matcher.data.template_table import TemplateTable  # noqa: E402
from matcher.engine.pose import bbox_of_mask, projective_translation  # noqa: E402
from matcher.nets.checkpoint import load_model  # noqa: E402
from matcher.refine import Refiner, make_config  # noqa: E402
from posekit.geometry.pose_error import geodesic_deg  # noqa: E402
from template_bank import Bank  # noqa: E402

BANK_ARGS = ["--models", "builtin:suzanne", "--preset", "custom", "--level", "2", "--hemisphere",
             "upper", "--size", "224", "--samples", "4", "--quiet"]


@pytest.fixture(scope="module")
def bank(tmp_path_factory):
    out = tmp_path_factory.mktemp("refine") / "suzanne.h5"
    proc = run_render([*BANK_ARGS, "--out", out])
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.fixture(scope="module")
def refiner(bank):
    model = load_model("pretrained")
    return Refiner(model, TemplateTable.build([Bank(bank)]))


def _neighbour(t, j: int) -> int:
    d = t.view_dir @ t.view_dir[j]
    d[j] = -2
    return int(np.argmax(d))


def _coarse(t, i: int, j: int):
    """Template i's pose as the coarse estimate of template j's image (projective t)."""
    t0 = projective_translation(t.t_m2c[i], t.K[i], bbox_of_mask(t.image(i, "mask")), t.K[j],
                                bbox_of_mask(t.image(j, "mask")))
    return t.R_m2c[i], t0


@needs_bpy
def test_neighbours_pose_is_refined_to_the_templates_own(refiner):
    """Each template's image as the query, its nearest neighbour's pose (15-23 deg away) as
    the coarse estimate: refinement and its reseed round land on the query's own view (a known
    answer: that template's pose) for most views; views near the pole are left out (their
    neighbours differ mostly by the in-plane angle the templates do not carry)."""
    t = refiner.templates
    before, after, home, depth_ratio = [], [], [], []
    for j in np.flatnonzero(t.view_dir[:, 2] <= 0.8):
        i = _neighbour(t, j)
        R0, t0 = _coarse(t, i, j)
        res = refiner.refine(t.image(j), t.K[j], [(i, R0, t0)])
        assert not res.fallback and res.inliers >= 12
        assert res.hypothesis == 0  # the one given, whichever template the reseed ended on
        before.append(float(geodesic_deg(R0, t.R_m2c[j])))
        after.append(float(geodesic_deg(res.R_m2c, t.R_m2c[j])))
        home.append(res.row == j)
        if res.row == j:  # matched against its own image: the pose itself, within the pull
            # of the neighbouring templates the featuremetric stage aligns as well (their
            # features saw the points from 15-23 deg away; measured: at most 1.2 deg)
            assert after[-1] < 1.5
            t_dir = res.t_m2c / np.linalg.norm(res.t_m2c)
            assert np.linalg.norm(t_dir - t.t_m2c[j] / np.linalg.norm(t.t_m2c[j])) < 4e-3
            depth_ratio.append(res.t_m2c[2] / t.t_m2c[j][2])
    assert len(before) > 20 and min(before) > 10, before
    # measured on 2026-12-24: 2 in 3 views land home; the median error falls from 17.9 to 0
    assert np.mean(home) >= 0.5, (before, after)
    assert np.median(after) < 0.4 * np.median(before), (before, after)
    # the featuremetric stage moves the depth too (fm_depth): within 1 % of the truth
    # (measured: at most 0.84 %), where the box's depth alone allowed 15 %
    assert np.abs(np.array(depth_ratio) - 1).max() < 0.02, depth_ratio


@needs_bpy
def test_own_pose_stays_and_more_inliers_win(refiner):
    t = refiner.templates
    j = 30
    i = _neighbour(t, j)
    res = refiner.refine(t.image(j), t.K[j], [(i, *_coarse(t, i, j)), (j, t.R_m2c[j],
                                                                        t.t_m2c[j])])
    assert res.row == j  # the template of the query's own view matches best
    assert float(geodesic_deg(res.R_m2c, t.R_m2c[j])) < 2.0


@needs_bpy
def test_least_featuremetric_cost_picks_the_own_view(refiner):
    """``fm_select="cost"``: the hypotheses all aligned, the least cost wins; from a
    neighbour's pose and the query's own, the own view wins, with its pose."""
    t = refiner.templates
    by_cost = Refiner(refiner.model, t, {"fm_select": "cost"})
    j = 30
    i = _neighbour(t, j)
    res = by_cost.refine(t.image(j), t.K[j], [(i, *_coarse(t, i, j)), (j, t.R_m2c[j],
                                                                        t.t_m2c[j])])
    assert not res.fallback
    assert float(geodesic_deg(res.R_m2c, t.R_m2c[j])) < 1.5


@needs_bpy
@pytest.mark.parametrize("over", [{"pnp": "ransac"}, {"pnp": "both"},
                                  {"fm_select": "pnp_inliers"}, {"match_points": 0}])
def test_other_fits_and_choices_land_on_the_own_view(refiner, over):
    """RANSAC, both fits, the choice before the reseed round and every cell matched: from a
    neighbour's pose and the query's own, each lands on the own view."""
    t = refiner.templates
    other = Refiner(refiner.model, t, over)
    j = 30
    i = _neighbour(t, j)
    res = other.refine(t.image(j), t.K[j], [(i, *_coarse(t, i, j)), (j, t.R_m2c[j],
                                                                      t.t_m2c[j])])
    assert not res.fallback and res.inliers >= 12
    assert float(geodesic_deg(res.R_m2c, t.R_m2c[j])) < 1.5


@needs_bpy
def test_no_supported_hypothesis_falls_back_to_the_first_coarse_pose(refiner):
    t = refiner.templates
    res = refiner.refine(t.image(3), t.K[3], [(3, t.R_m2c[3], None)])
    assert res.fallback and res.inliers == 0 and res.row == 3
    np.testing.assert_array_equal(res.R_m2c, t.R_m2c[3])
    with pytest.raises(ValueError, match="no hypothesis"):
        refiner.refine(t.image(3), t.K[3], [])


@pytest.mark.parametrize("over, match", [({"levle": "s4"}, "levle"), ({"level": "s2"}, "level"),
                                          ({"top_k": 0}, "top_k"), ({"radii_px": []}, "radii"),
                                          ({"depth": "lidar"}, "depth"),
                                          ({"fm_select": "best"}, "fm_select"),
                                          ({"pnp": "lmeds"}, "pnp"),
                                          ({"featuremetric": 0, "fm_select": "cost"},
                                           "fm_select"), ({"fm_rounds": 0}, "fm_rounds")])
def test_bad_configs_are_refused_by_name(over, match):
    with pytest.raises(ValueError, match=match):
        make_config(over)


@needs_bpy
def test_eval_refine_reports_the_refined_variant_with_bop_scores(bank, tmp_path):
    import shutil

    # a copy: the module's refiner holds the fixture's bank open, and eval writes features
    bank = shutil.copy(bank, tmp_path / "bank.h5")
    frames = tmp_path / "bop"
    proc = run_render(["--mode", "queries", "--models", "builtin:suzanne", "--samples", "4",
                       "--quiet", "--test-set", "--backgrounds", "none", "--num-queries", "4",
                       "--full-frame", "--set-query", "occluders=[0,1]", "--out", frames])
    assert proc.returncode == 0, proc.stderr
    env = {**os.environ, "PYTHONPATH": str(ROOT)}

    def run(*args):
        return subprocess.run([sys.executable, "-m", *args], cwd=ROOT, env=env,
                              capture_output=True, text=True, timeout=600)

    proc = run("matcher.prepare", "--dataset", "bop", "--root", str(frames), "--out",
               str(tmp_path / "q.h5"), "--quiet")
    assert proc.returncode == 0, proc.stderr
    out = tmp_path / "eval"
    proc = run("matcher.eval", "--checkpoint", "pretrained", "--bank", str(bank), "--queries",
               str(tmp_path / "q.h5"), "--out", str(out), "--refine", "--set-refine", "top_k=2",
               "--models",
               str(frames / "models"), "--figures", "0", "--no-progress")
    assert proc.returncode == 0, proc.stderr
    variants = json.loads((out / "metrics.json").read_text())["sets"]["q"]["variants"]
    assert set(variants) == {"Sim* (M, O)", "refined"}
    for v in variants.values():  # prepared real-style frames: depth shows the scene
        assert 0 <= v["AR_MSSD"] <= 1 and 0 <= v["AR_MSPD"] <= 1 and 0 <= v["AR_VSD"] <= 1
        assert v["AR"] == pytest.approx(np.mean([v["AR_VSD"], v["AR_MSSD"], v["AR_MSPD"]]))
        assert v["median_rotation_error_deg"] >= 0
    report = (out / "report.md").read_text()
    assert "### Pose accuracy" in report and "| refined |" in report
    ref = variants["refined"]
    assert ref["queries"] == 4 and 0 <= ref["refine_fallbacks"] <= 4
    # one object, mild scenes: the refined poses are at least as good by MSPD
    assert ref["AR_MSPD"] >= variants["Sim* (M, O)"]["AR_MSPD"] - 0.1
    # known object: the refined hypotheses come from the query's own object only
    proc = run("matcher.eval", "--checkpoint", "pretrained", "--bank", str(bank), "--queries",
               str(tmp_path / "q.h5"), "--out", str(tmp_path / "known"), "--refine",
               "--known-object", "--set-refine", "top_k=2", "--figures", "0", "--no-progress")
    assert proc.returncode == 0, proc.stderr
    known = json.loads((tmp_path / "known" / "metrics.json").read_text())
    assert known["sets"]["q"]["variants"]["refined"]["recognition"]["overall"] == 1.0
    proc = run("matcher.eval", "--checkpoint", "pretrained", "--bank", str(bank), "--queries",
               str(tmp_path / "q.h5"), "--out", str(tmp_path / "e2"), "--refine",
               "--set-refine", "top_k=0")
    assert proc.returncode == 2 and "top_k" in proc.stderr
