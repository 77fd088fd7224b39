"""matcher.prepare marks what it writes: protocol test sets (refused by matcher.train) and the
LINEMOD training side (seen objects' frames outside the 109-frame holdout); the T-LESS
visibility rule (visib_fract >= 0.1) applied by default and its count reported."""

from __future__ import annotations

import json
import os
import shutil

import pytest
from test_prepare import _run, _tless_args, _tless_folder, mini  # noqa: F401 (fixture)

import template_bank as tb
from matcher.data.protocols import lm_test_set, lm_train_set


def _lm_with_many_cat_frames(mini, root, n: int = 112):  # noqa: F811
    """A copy of bop_mini's lm folder whose cat scene has ``n`` frames (frame 0 repeated,
    by symlinks): more than the 109 of the seen holdout, so a training side exists."""
    shutil.copytree(mini / "lm" / "models", root / "models")
    src, dst = mini / "lm" / "test" / "000006", root / "test" / "000006"
    (dst / "rgb").mkdir(parents=True)
    (dst / "mask").mkdir()
    gt, cam, info = (json.loads((src / f).read_text()) for f in
                     ("scene_gt.json", "scene_camera.json", "scene_gt_info.json"))
    for i in range(n):
        os.symlink(src / "rgb" / "000000.png", dst / "rgb" / f"{i:06d}.png")
        os.symlink(src / "mask" / "000000_000000.png", dst / "mask" / f"{i:06d}_000000.png")
    for name, d in (("scene_gt.json", gt), ("scene_camera.json", cam),
                    ("scene_gt_info.json", info)):
        (dst / name).write_text(json.dumps({str(i): d["0"] for i in range(n)}))
    return root


def test_prepared_test_sets_are_marked_and_refused_by_training(mini, tmp_path, capsys):  # noqa: F811
    out = tmp_path / "cat.h5"
    code, text = _run(capsys, "--dataset", "lm", "--root", mini / "lm", "--split", "split2",
                      "--test-set", "unseen", "--size", "64", "--out", out)
    assert code == 0 and "purpose test" in text
    with tb.load_bank(out) as b:
        assert b.config["purpose"] == "test" and b.config["test_set"] == "unseen"
    pytest.importorskip("torch")
    from matcher.training.cli import main as train_main

    run = tmp_path / "run"
    assert train_main(["--templates", str(out), "--queries", str(out), "--out", str(run),
                       "progress=false", "tensorboard=false"]) == 2
    assert f"{out} is a test set" in capsys.readouterr().err
    assert not run.exists()


def test_lm_training_side_is_the_seen_frames_outside_the_holdout(mini, tmp_path, capsys):  # noqa: F811
    root = _lm_with_many_cat_frames(mini, tmp_path / "lm")
    out = tmp_path / "train.h5"
    code, text = _run(capsys, "--dataset", "lm", "--root", root, "--split", "split1",
                      "--train", "--obj-ids", "6", "--size", "64", "--out", out)
    assert code == 0, text
    held = {(r.scene_id, r.im_id) for r in lm_test_set(root, "split1", "seen", obj_ids=[6])}
    train = {(r.scene_id, r.im_id) for r in lm_train_set(root, "split1", obj_ids=[6])}
    assert len(held) == 109 and len(train) == 3 and not held & train
    with tb.load_bank(out) as b:
        assert b.config["purpose"] == "training" and b.config["test_set"] is None
        got = set(zip(b.read("scene_id").tolist(), b.read("im_id").tolist(), strict=True))
    assert got == train
    # unseen objects of a split have no training side; other datasets neither
    code, text = _run(capsys, "--dataset", "lm", "--root", root, "--split", "split2",
                      "--train", "--obj-ids", "6", "--size", "64", "--out", tmp_path / "x.h5")
    assert code != 0 and "no instance in the training side" in text
    assert not (tmp_path / "x.h5").exists()


def test_tless_visibility_rule_applies_by_default(mini, tmp_path, capsys):  # noqa: F811
    root = _tless_folder(mini, tmp_path / "tless", (372.0, 280.0))[0]
    info_path = root / "test_primesense" / "000001" / "scene_gt_info.json"
    info = json.loads(info_path.read_text())
    info["0"][0]["visib_fract"] = 0.05  # below BOP'19's 0.1: not evaluated
    info_path.write_text(json.dumps(info))
    code, text = _run(capsys, *_tless_args(root, tmp_path / "t.h5"))
    assert code != 0 and "is empty" in text  # the only target instance is filtered
    info["0"][0]["visib_fract"] = float(info["0"][0]["px_count_visib"]
                                        / info["0"][0]["px_count_all"])  # 0.70, as the masks
    info_path.write_text(json.dumps(info))
    code, text = _run(capsys, *_tless_args(root, tmp_path / "t8.h5"), "--min-visib", "0.8")
    assert code != 0 and "is empty" in text
    code, text = _run(capsys, *_tless_args(root, tmp_path / "t1.h5"))
    assert code == 0 and "0 target instances with visib_fract < 0.1 are not evaluated" in text
    with tb.load_bank(tmp_path / "t1.h5") as b:
        assert b.config["min_visib_fract"] == 0.1 and len(b) == 1
