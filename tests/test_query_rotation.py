"""Query in-plane rotations at search time (matcher.search.query_rotation): the image rotation's
convention against the bank's (posekit.geometry.poses.apply_inplane), option parsing, and an
evaluation whose queries are rolled templates: the right rotation wins and the pose comes back
in the query's own frame."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import bankgen  # noqa: E402
import trainbanks  # noqa: E402

from matcher.nets import checkpoint as ckpt  # noqa: E402
from matcher.nets.models import build_model  # noqa: E402
from matcher.search.query_rotation import (  # noqa: E402
    best_rotation,
    parse_rotations,
    rotate_images,
    unrotate,
)
from posekit.geometry.poses import apply_inplane, look_at, project, transform  # noqa: E402
from template_bank import save_bank  # noqa: E402


def test_parse_rotations():
    assert parse_rotations(None) == (0.0,) and parse_rotations("") == (0.0,)
    assert parse_rotations("-5,0,5") == (-5.0, 0.0, 5.0)
    for bad, says in (("a,b", "comma-separated"), ("0,90", "within"), ("5,5", "repeated"),
                      ("nan", "finite")):
        with pytest.raises(ValueError, match=says):
            parse_rotations(bad)


def test_zero_is_the_identity_and_a_turn_undoes_the_opposite_turn():
    yy, xx = np.mgrid[:40, :40]
    phase = np.array([0.0, 1.0, 2.0])[:, None, None]
    smooth = 0.5 + 0.5 * np.sin(xx / 3.0 + phase) * np.cos(yy / 4.0)  # (3, 40, 40)
    x = torch.from_numpy(np.stack([smooth, smooth[::-1]]).astype(np.float32))
    assert rotate_images(x, 0.0) is x
    back = rotate_images(rotate_images(x, 12.0), -12.0)
    centre = torch.from_numpy(((xx - 19.5) ** 2 + (yy - 19.5) ** 2) < 14 ** 2)
    # bilinear twice blurs; away from the corners the image comes back
    assert (back - x).abs()[..., centre].mean() < 0.03
    assert (rotate_images(x, 12.0) - x).abs()[..., centre].mean() > 0.1


@pytest.mark.parametrize("deg", [10.0, -25.0])
def test_rotation_follows_the_bank_inplane_convention(deg):
    """A point's image after rotate_images(a) is its projection under apply_inplane(., a)."""
    size = 64
    K = np.array([[80.0, 0, (size - 1) / 2], [0, 80.0, (size - 1) / 2], [0, 0, 1]])
    R, t = look_at(np.array([0.3, -0.5, 0.8]), 400.0)
    X = np.array([[60.0, -20.0, 30.0]])
    u, v = np.rint(project(K, transform(R, t, X))[0]).astype(int)
    img = torch.zeros(1, 3, size, size)
    img[0, :, v - 1:v + 2, u - 1:u + 2] = 1.0
    out = rotate_images(img, deg)[0, 0].numpy()
    R2, t2 = apply_inplane(R, t, deg)
    expect = project(K, transform(R2, t2, X))[0]
    yy, xx = np.mgrid[:size, :size]
    found = np.array([(out * xx).sum(), (out * yy).sum()]) / out.sum()  # centroid, px
    assert np.abs(found - expect).max() < 0.6
    # and unrotate() takes the rotated view's pose back to the original one
    R3, t3 = unrotate(R2, t2, deg)
    np.testing.assert_allclose(R3, R, atol=1e-12)
    np.testing.assert_allclose(t3, t, atol=1e-9)


def test_best_rotation_ignores_missing_scores():
    s = np.array([[0.2, 0.5, 0.1], [np.nan, 0.1, 0.3], [0.4, 0.4, np.nan]])
    assert best_rotation(s).tolist() == [1, 2, 0]


def _rolled_queries(path, bank_rows, roll_deg):
    """The template views as queries rolled by ``roll_deg`` (rendered, not resampled: the
    textured sphere of trainbanks seen under apply_inplane(R, t, roll))."""
    size = bank_rows["rgb"].shape[1]
    c, rad = (size - 1) / 2, size / 4
    yy, xx = np.mgrid[:size, :size]
    a, b = (xx - c) / rad, (yy - c) / rad
    inside = a ** 2 + b ** 2 <= 1
    z = np.sqrt(np.clip(1 - a ** 2 - b ** 2, 0, 1))
    R, t = apply_inplane(bank_rows["R_m2c"], bank_rows["t_m2c"], roll_deg)
    rgb = np.stack([trainbanks._texture(a[..., None] * r[0] + b[..., None] * r[1]
                                        - z[..., None] * r[2], int(o)) * inside[..., None]
                    for r, o in zip(R, bank_rows["obj_id"], strict=True)])
    n = len(R)
    rows = {"obj_id": bank_rows["obj_id"], "R_m2c": R, "t_m2c": t, "K": bank_rows["K"],
            "view_dir": bank_rows["view_dir"], "rgb": (rgb * 255).round().astype(np.uint8),
            "mask": bank_rows["mask"], "mask_visib": bank_rows["mask"].copy(),
            "visib_fract": np.ones(n, np.float32), "scene_id": np.full(n, 7, np.int32),
            "im_id": np.arange(n, dtype=np.int32), "inst_id": np.zeros(n, np.int32),
            "crop_flags": np.zeros(n, np.uint8),
            "inplane_deg": np.full(n, roll_deg % 360.0, np.float32)}
    return save_bank(path, "queries", bankgen.objects((1, 2)), rows, config={"test": 1},
                     producer="test_query_rotation", overwrite=True,
                     optional_fields=("inplane_deg",))


SIZE, ROLL = 48, 20.0  # the rolled-query tests: 48 px, queries rolled by 20 deg


def _rolled_setup(tmp_path, with_run: bool = False):
    """Template bank, the same views as rolled queries, and (``with_run``) a seeded untrained
    Base checkpoint: (bank path, query path, run dir or None)."""
    rows = trainbanks.render_rows((1, 2), SIZE, level=1)
    bank = trainbanks.write(tmp_path / "t.h5", (1, 2), SIZE, level=1)
    qpath = _rolled_queries(tmp_path / "q.h5", rows, ROLL)
    run = None
    if with_run:
        torch.manual_seed(0)
        run = str(tmp_path / "run")
        ckpt.save(run, build_model("base", input_size=SIZE, feature_dim=8),
                  {"banks": {}, "step": 0, "epoch": 0})
    return bank, qpath, run


def test_rolled_queries_are_matched_under_the_opposite_rotation(tmp_path):
    from matcher.evaluation.evaluator import Evaluation, Variant, open_query_bank

    roll = ROLL
    bank, qpath, run = _rolled_setup(tmp_path, with_run=True)
    ev = Evaluation(run, [str(bank)], progress=False, query_rotations=(-roll, 0.0, roll))
    qb = open_query_bank(qpath)
    sel, _ = ev.select_queries(qb)
    feats = ev.query_features(qb, sel)
    assert feats.shape[:2] == (len(sel), 3) and feats.ndim == 5
    pred = ev.run(qb, sel, feats, Variant())
    # the query turned by -roll is the template again: that rotation wins on (nearly) all
    won = pred["query_rotation_deg"] == -roll
    assert won.mean() >= 0.9
    right = won & (pred["pred_template"] == np.arange(len(sel)))
    assert right.mean() >= 0.9
    # its pose is the query's own (in-plane included), not the template's
    R_gt = qb.read("R_m2c")[sel]
    cos = (np.trace(np.swapaxes(pred["pred_R_m2c"], 1, 2) @ R_gt, axis1=1, axis2=2) - 1) / 2
    err_deg = np.rad2deg(np.arccos(np.clip(cos, -1, 1)))
    assert np.all(err_deg[right] < 1e-3)


def test_training_aligns_the_positive_to_the_query_roll(tmp_path):
    """align_inplane: the positive template is turned by the query's residual roll, so that
    it shows what the query shows (here exactly: the queries are rolled renders)."""
    from matcher.training.pairs import PairDataset, pair_queries, template_table
    from template_bank import Bank

    size, roll = SIZE, ROLL
    bank, qpath, _ = _rolled_setup(tmp_path)
    qbank = Bank(qpath)
    index = template_table([Bank(bank)])
    qrows, pos, counts = pair_queries(qbank, index, np.arange(len(qbank)), 5.0)
    assert counts["pairs"] == len(qbank)
    pairs = np.stack([np.zeros(len(qrows), np.int64), qrows, pos], axis=1)
    plain = PairDataset([qbank], pairs, index, size)
    aligned = PairDataset([qbank], pairs, index, size, align_inplane=True)
    assert aligned.residual_inplane(0, 0, int(pos[0])) == pytest.approx(roll)
    for i in (0, 5):
        q, t0, m0, _ = plain[i]
        _, t1, m1, _ = aligned[i]
        torch.testing.assert_close(t1, rotate_images(t0[None], roll)[0])
        inside = m1 > 0
        assert (q - t1).abs()[:, inside].mean() < 0.5 * (q - t0).abs()[:, inside].mean()
        assert abs(int(m1.sum()) - int(m0.sum())) <= 0.05 * m0.sum()  # the disc stays a disc


def test_training_config_checks_the_rotation_keys():
    from matcher.training.config import ConfigError, check, resolve

    check(resolve(None, ["val_query_rotations=[-5,0,5]", "align_inplane=true"]))
    for bad in ("val_query_rotations=5", "val_query_rotations=[]", "val_query_rotations=[0,0]",
                "val_query_rotations=[90]", "align_inplane=1"):
        with pytest.raises(ConfigError, match=bad.split("=")[0]):
            check(resolve(None, [bad]))


def test_training_validation_searches_under_the_rotations(tmp_path):
    """validate(): with val_query_rotations the rolled queries find their own templates."""
    from matcher.training.config import resolve
    from matcher.training.pairs import template_table
    from matcher.training.validation import validate
    from template_bank import Bank

    roll = ROLL
    bank, qpath, _ = _rolled_setup(tmp_path)
    index = template_table([Bank(bank)])
    qbank = Bank(qpath)
    val = {"queries": [(qbank, np.arange(len(qbank)))], "templates": np.arange(len(index.obj))}
    torch.manual_seed(0)
    model = build_model("base", input_size=SIZE, feature_dim=8)
    acc = {}
    for rot in ("[0]", f"[{-roll},0]"):
        cfg = resolve(None, [f"val_query_rotations={rot}", "score=sim_star"])
        acc[rot] = validate(model, index, val, cfg, "cpu")["acc15"]
    assert acc[f"[{-roll},0]"] == 1.0 and acc["[0]"] < 1.0


def test_pose_estimator_takes_the_same_rotations(tmp_path):
    """PoseEstimator(query_rotations=...) agrees with the evaluation's choice, query by query,
    and returns each template once with its rotation."""
    from matcher.engine.estimator import PoseEstimator
    from matcher.evaluation.evaluator import Evaluation, Variant, open_query_bank

    bank, qpath, run = _rolled_setup(tmp_path, with_run=True)
    rot = (-ROLL, 0.0, ROLL)
    ev = Evaluation(run, [str(bank)], progress=False, query_rotations=rot)
    est = PoseEstimator(run, [bank], query_rotations=rot)
    qb = open_query_bank(qpath)
    sel, _ = ev.select_queries(qb)
    pred = ev.run(qb, sel, ev.query_features(qb, sel), Variant())
    for i in (0, 3, 7):
        hyps = est.estimate(qb.read("rgb", int(sel[i])), k=5)
        assert len({h.template for h in hyps}) == 5
        assert [h.score for h in hyps] == sorted((h.score for h in hyps), reverse=True)
        assert hyps[0].template == pred["pred_template"][i]
        assert hyps[0].query_rotation_deg == pred["query_rotation_deg"][i]
        np.testing.assert_allclose(hyps[0].R_m2c, pred["pred_R_m2c"][i], atol=1e-9)
    with pytest.raises(ValueError, match="one per query rotation"):
        est.search(est.features(qb.read("rgb", 0))[:1])
