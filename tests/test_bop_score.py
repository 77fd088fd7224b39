"""``python -m matcher.bop_score``: BOP's AR of a results file against a BOP folder (written by
the full-frame query renderer): the ground truth as results scores 1, a known translation error
gives the recall the thresholds imply, only the best-scoring estimates count, a missing estimate
is a miss, and bad inputs exit 2 naming the file."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_render_util import needs_bpy, run_render

from matcher.bop_score import main
from matcher.data.bop import BopScene
from matcher.evaluation.bop_metrics import MSPD_THRESHOLDS_PX, MSSD_TAUS
from matcher.prediction.results import ResultRow, save_results_csv
from posekit.bop.io import read_models_info

pytestmark = [pytest.mark.render, needs_bpy]
FRAME = ["--full-frame", "--K", "286,286.2,162.4,121", "--frame-size", "320,240"]


@pytest.fixture(scope="module")
def bop(tmp_path_factory):
    out = tmp_path_factory.mktemp("score") / "bop"
    proc = run_render(["--mode", "queries", "--models", "builtin:suzanne", "--samples", "4",
                       "--quiet", "--test-set", "--backgrounds", "none", "--num-queries", "3",
                       "--set-query", "occluders=[0,1]", *FRAME, "--out", out])
    assert proc.returncode == 0, proc.stderr
    return out


def _gt_rows(bop, shift_mm=(0.0, 0.0, 0.0), score=1.0) -> list[ResultRow]:
    scene = BopScene(bop / "test", 1)
    return [ResultRow(1, im, g.obj_id, score, g.R_m2c, g.t_m2c + np.array(shift_mm), 0.1)
            for im, insts in scene.gt.items() for g in insts]


def _score(bop, tmp_path, rows, *extra) -> dict:
    save_results_csv(tmp_path / "r.csv", rows)
    assert main([str(tmp_path / "r.csv"), "--root", str(bop), "--visib-gt-min", "0",
                 "--out", str(tmp_path / "s.json"), *extra]) == 0
    return json.loads((tmp_path / "s.json").read_text())


def test_ground_truth_as_results_scores_one(bop, tmp_path):
    s = _score(bop, tmp_path, _gt_rows(bop), "--vsd")
    o = s["overall"]
    assert o["targets"] == 3 and s["estimates"] == 3
    assert o["AR_MSSD"] == o["AR_MSPD"] == pytest.approx(1.0)
    assert o["AR_VSD"] == pytest.approx(1.0) and o["AR"] == pytest.approx(1.0)


def test_a_translation_error_gives_the_recall_its_thresholds_imply(bop, tmp_path):
    d = read_models_info(bop / "models" / "models_info.json")[1]["diameter"]
    shift = 0.12 * d  # MSSD = 0.12 d for every target: correct for tau 0.15 .. 0.5
    s = _score(bop, tmp_path, _gt_rows(bop, (shift, 0.0, 0.0)))
    assert s["overall"]["AR_MSSD"] == pytest.approx(np.mean([0.12 < t for t in MSSD_TAUS]))
    # MSPD of a sideways shift: about f * shift / z px, scaled to 640 px width (x2 here)
    assert 0 < s["overall"]["AR_MSPD"] < 1
    assert len(MSPD_THRESHOLDS_PX) == 10


def test_only_the_best_scoring_estimate_counts_and_a_missing_one_is_a_miss(bop, tmp_path):
    good = _gt_rows(bop, score=0.5)
    bad = _gt_rows(bop, (0.0, 0.0, 400.0), score=0.9)  # far off, but scored higher
    s = _score(bop, tmp_path, good + bad)
    assert s["overall"]["AR_MSSD"] == pytest.approx(0.0)
    s = _score(bop, tmp_path, good[:2])  # the third target has no estimate
    assert s["overall"]["AR_MSSD"] == pytest.approx(2 / 3)
    assert s["per_object"]["1"]["targets"] == 3


def test_bad_inputs_exit_2_naming_the_file(bop, tmp_path, capsys):
    assert main([str(tmp_path / "none.csv"), "--root", str(bop)]) == 2
    assert "none.csv" in capsys.readouterr().err
    (tmp_path / "bad.csv").write_text("scene_id,im_id,obj_id,score,R,t,time\n1,0,1,x\n")
    assert main([str(tmp_path / "bad.csv"), "--root", str(bop)]) == 2
    assert "bad.csv" in capsys.readouterr().err
    save_results_csv(tmp_path / "r.csv", _gt_rows(bop))
    assert main([str(tmp_path / "r.csv"), "--root", str(tmp_path)]) == 2
    assert "split folder" in capsys.readouterr().err
