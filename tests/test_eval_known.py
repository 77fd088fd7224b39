"""matcher.eval against known answers: templates as queries, swapped labels, missing templates.

An image that is in the bank has exactly one perfect match (the same features at every cell,
Sim* = 1), whatever the network's weights, so these answers hold for an untrained network:
templates (and in-plane rotations of them that the bank holds) as queries give Acc15 =
recognition = 100 %; relabelling k of n queries as another object gives recognition 1 - k/n
exactly; queries of an object without templates are misses, never dropped.
"""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")
pytest.importorskip("numba")

import bankgen  # noqa: E402
import trainbanks  # noqa: E402

from matcher.evaluation.cli import main as eval_main  # noqa: E402
from matcher.evaluation.metrics import summarize  # noqa: E402
from matcher.nets import checkpoint as ckpt  # noqa: E402
from matcher.nets.models import build_model  # noqa: E402
from posekit.geometry.poses import apply_inplane  # noqa: E402
from template_bank import save_bank  # noqa: E402

SIZE = 32


def _with_rot90(rows: dict) -> dict:
    """The rows plus their images turned by 90 deg counter-clockwise (exact: np.rot90 about the
    image centre, which is the principal point of these crops), with the matching pose."""
    turned = {k: v.copy() for k, v in rows.items()}
    for k in ("rgb", "mask", "depth_mm"):
        turned[k] = np.rot90(rows[k], 1, axes=(1, 2)).copy()
    turned["R_m2c"], turned["t_m2c"] = apply_inplane(rows["R_m2c"], rows["t_m2c"], 90.0)
    turned["inplane_deg"] = np.full(len(rows["obj_id"]), 90.0, np.float32)
    cat = {k: np.concatenate([rows[k], turned[k]]) for k in rows}
    order = np.argsort(cat["obj_id"], kind="stable")  # rows of an object stay contiguous
    return {k: v[order] for k, v in cat.items()}


def _as_queries(rows: dict) -> dict:
    n = len(rows["obj_id"])
    q = {k: rows[k].copy() for k in ("rgb", "mask", "R_m2c", "t_m2c", "K", "obj_id",
                                     "view_dir")}
    q.update(mask_visib=rows["mask"].copy(), visib_fract=np.ones(n, np.float32),
             scene_id=np.full(n, 3, np.int32), im_id=np.arange(n, dtype=np.int32),
             inst_id=np.zeros(n, np.int32), crop_flags=np.zeros(n, np.uint8))
    return q


@pytest.fixture(scope="module")
def known(tmp_path_factory):
    d = tmp_path_factory.mktemp("known")
    rows = _with_rot90(trainbanks.render_rows((1, 2), SIZE, level=1))
    bank = save_bank(d / "t.h5", "templates", bankgen.objects((1, 2)), rows,
                     config={"test": "known"}, producer="test", overwrite=True)
    torch.manual_seed(0)
    run = d / "run"
    ckpt.save(run, build_model("base", input_size=SIZE, feature_dim=8),
              {"banks": {}, "pair_objects": [], "step": 0, "epoch": 0})
    return d, rows, bank, run


def _eval(d, bank, run, queries, name, *extra) -> dict:
    out = d / name
    assert eval_main(["--checkpoint", str(run), "--bank", str(bank), "--queries", str(queries),
                      "--out", str(out), "--no-progress", "--figures", "0", *extra]) == 0
    return json.loads((out / "metrics.json").read_text())


def test_templates_and_their_inplane_rotations_as_queries_are_all_correct(known):
    d, rows, bank, run = known
    q = save_bank(d / "q_self.h5", "queries", bankgen.objects((1, 2)), _as_queries(rows),
                  config={"test": "self"}, producer="test", overwrite=True)
    m = _eval(d, bank, run, q, "self")
    assert m["queries"] == len(rows["obj_id"]) and m["queries"] % 2 == 0
    assert m["acc15"] == 1.0 and m["recognition"]["overall"] == 1.0
    assert m["mean_pose_error_deg"] == pytest.approx(0.0, abs=1e-6)
    assert m["sets"]["q_self"]["searched_objects"] == [1, 2]


def test_swapped_labels_give_exactly_that_recognition(known):
    d, rows, bank, run = known
    q = _as_queries(rows)
    n = len(q["obj_id"])
    swap = np.arange(0, n, 4)  # every fourth query is labelled as the other object
    q["obj_id"][swap] = 3 - q["obj_id"][swap]
    order = np.argsort(q["obj_id"], kind="stable")
    q = {k: v[order] for k, v in q.items()}
    path = save_bank(d / "q_swap.h5", "queries", bankgen.objects((1, 2)), q,
                     config={"test": "swap"}, producer="test", overwrite=True)
    m = _eval(d, bank, run, path, "swap")
    assert m["queries"] == n
    assert m["recognition"]["overall"] == pytest.approx(1 - len(swap) / n, abs=1e-12)
    assert m["acc15"] == pytest.approx(1 - len(swap) / n, abs=1e-12)
    assert m["acc15_se"] == pytest.approx(np.sqrt(0.75 * 0.25 / n), abs=1e-12)


@pytest.mark.parametrize("known_object", [False, True])
def test_queries_without_templates_are_misses(known, known_object):
    d, rows, bank, run = known
    q = _as_queries(rows)
    n = len(q["obj_id"])
    gone = np.flatnonzero(q["obj_id"] == 2)[:5]
    q["obj_id"][gone] = 9  # an object the banks do not hold
    order = np.argsort(q["obj_id"], kind="stable")
    q = {k: v[order] for k, v in q.items()}
    path = save_bank(d / f"q_miss{int(known_object)}.h5", "queries",
                     bankgen.objects((1, 2, 9)), q, config={"test": "miss"}, producer="test",
                     overwrite=True)
    m = _eval(d, bank, run, path, f"miss{int(known_object)}",
              *(["--known-object"] if known_object else []))
    entry = m["sets"][path.stem]
    assert entry["counts"]["evaluated"] == n and entry["counts"]["no_templates"] == 5
    assert entry["counts"]["objects_without_templates"] == [9]
    assert m["acc15"] == pytest.approx((n - 5) / n, abs=1e-12)
    per = next(iter(entry["variants"].values()))["per_object"]
    assert per["9"]["acc15"] == 0.0 and per["9"]["recognition"] == 0.0
    assert per["9"]["failures"] == (5 if known_object else 0)


def test_recognition_for_free_is_warned_about(known, capsys):
    d, rows, bank, run = known
    q = _as_queries({k: v[rows["obj_id"] == 1] for k, v in rows.items()})
    path = save_bank(d / "q_one.h5", "queries", bankgen.objects((1,)), q,
                     config={"test": "one"}, producer="test", overwrite=True)
    m = _eval(d, bank, run, path, "one")
    entry = m["sets"]["q_one"]
    assert entry["searched_objects"] == [1]
    assert any("100 % by construction" in w for w in entry["warnings"])
    assert "100 % by construction" in capsys.readouterr().err
    assert "100 % by construction" in (d / "one" / "report.md").read_text()
    m = _eval(d, bank, run, path, "one_banks", "--group", "banks")
    assert m["sets"]["q_one"]["searched_objects"] == [1, 2]
    assert not any("construction" in w for w in m["sets"]["q_one"]["warnings"])


def test_trained_objects_are_flagged(known, tmp_path, capsys):
    d, rows, bank, _ = known
    run = tmp_path / "run_seen"
    ckpt.save(run, build_model("base", input_size=SIZE, feature_dim=8),
              {"banks": {}, "pair_objects": [2], "step": 0, "epoch": 0})
    local = tmp_path / "t.h5"
    local.write_bytes(bank.read_bytes())
    q = save_bank(tmp_path / "q.h5", "queries", bankgen.objects((1, 2)), _as_queries(rows),
                  config={"test": "self"}, producer="test", overwrite=True)
    m = _eval(tmp_path, local, run, q, "seen", "--reindex")  # the copy holds run's features
    assert m["trained_objects"] == [2]
    assert any("objects [2] formed training pairs" in w for w in m["sets"]["q"]["warnings"])


def test_failures_count_as_misses_in_every_rate():
    errors = {"obj_ok": np.array([True, True, True, False]),
              "pose_error_deg": np.array([1.0, 2.0, np.nan, 40.0]),
              "acc15": np.array([True, True, False, False]),
              "vsd_error": np.array([0.1, np.nan, 0.5, 0.2])}
    s = summarize(errors, np.array([1, 1, 1, 1]))
    assert s["acc15"] == 0.5 and s["failures"] == 1
    assert s["vsd_recall"] == 0.5 and s["vsd_failures"] == 1  # NaN is a miss, not dropped
    assert s["mean_pose_error_deg"] == pytest.approx((1 + 2 + 40) / 3)
    assert s["acc15_se"] == pytest.approx(0.25)
