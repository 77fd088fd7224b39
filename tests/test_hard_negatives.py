"""Hard negatives: the neighbour table, the (B, M) InfoNCE, the ignore mask, a training run."""

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torchvision")
pytest.importorskip("safetensors")
pytest.importorskip("tqdm")

import trainbanks  # noqa: E402

from matcher.data.template_table import TemplateTable  # noqa: E402
from matcher.nets.image_input import DataError  # noqa: E402
from matcher.training.cli import main  # noqa: E402
from matcher.training.hard_negatives import neighbour_views  # noqa: E402
from matcher.training.losses import info_nce  # noqa: E402
from matcher.training.sampler import negatives_to_ignore  # noqa: E402

torch.set_num_threads(2)
FAST = ["input_size=32", "batch_size=16", "warmup_iters=2", "progress=false", "log_every=1"]


def ring_table(n_views=12, objects=(1, 2), inplane=(0.0, 90.0)):
    """Views on a circle of the equator every 360 / n_views deg, per object and in-plane."""
    az = np.radians(np.arange(n_views) * 360.0 / n_views)
    dirs = np.stack([np.cos(az), np.sin(az), np.zeros(n_views)], 1)
    obj, vd, inp = [], [], []
    for o in objects:
        for a in inplane:
            obj += [o] * n_views
            vd.append(dirs)
            inp += [a] * n_views
    n = len(obj)
    eye = np.repeat(np.eye(3)[None], n, 0)
    return TemplateTable([], np.zeros(n, np.int64), np.arange(n), np.array(obj),
                         np.concatenate(vd), eye, np.zeros((n, 3)), eye, np.array(inp))


def test_neighbour_views_nearest_beyond_the_threshold_same_object_and_inplane():
    index = ring_table()  # 30 deg apart; rows: obj 1 / 0 deg 0-11, obj 1 / 90 deg 12-23, ...
    got = neighbour_views(index, np.array([0, 13, 30]), 4, 20.0)
    assert got.shape == (3, 4)
    for t, row in zip((0, 13, 30), got, strict=True):
        assert (index.obj[row] == index.obj[t]).all()
        assert (index.inplane_deg[row] == index.inplane_deg[t]).all()
        ang = np.degrees(np.arccos(np.clip(index.view_dir[row] @ index.view_dir[t], -1, 1)))
        np.testing.assert_allclose(ang, [30, 30, 60, 60], atol=1e-6)  # nearest first, >= 20
    assert set(got[0]) == {1, 11, 2, 10}
    assert 0 not in got[0]  # never the positive itself (0 deg < min_deg)
    # min_deg 31: the 30 deg ring is skipped
    ang = np.degrees(np.arccos(np.clip(index.view_dir[neighbour_views(index, [0], 2, 31.0)[0]]
                                       @ index.view_dir[0], -1, 1)))
    np.testing.assert_allclose(ang, [60, 60], atol=1e-6)


def test_neighbour_views_repeat_when_few_and_refuse_when_none():
    index = ring_table(n_views=3)  # 120 deg apart: 2 other views per object and angle
    got = neighbour_views(index, [0], 5, 10.0)
    assert list(got[0]) == [1, 2, 1, 2, 1]
    with pytest.raises(DataError, match="object 1 has no template 150 deg"):
        neighbour_views(index, [0], 2, 150.0)


def test_info_nce_rectangular_equals_the_formula():
    g = torch.Generator().manual_seed(0)
    s = torch.rand(4, 12, generator=g)
    tau = 0.1
    want = []
    for i in range(4):
        neg = torch.cat([s[i, :i], s[i, i + 1:]]) / tau
        want.append(torch.logsumexp(neg, 0) - s[i, i] / tau)
    torch.testing.assert_close(info_nce(s, tau), torch.stack(want).mean())
    # the square part alone is the paper's loss; a strong extra negative raises it
    base = info_nce(s[:, :4], tau)
    hard = s.clone()
    hard[:, 4:] = -10.0
    torch.testing.assert_close(info_nce(hard, tau), base, atol=1e-4, rtol=0)
    hard[:, 4] = s.diagonal()  # a negative as good as the positive
    assert info_nce(hard, tau) > base + 0.1
    ce = torch.nn.functional.cross_entropy(s / tau, torch.arange(4))
    torch.testing.assert_close(info_nce(s, tau, exclude_positive=False), ce)
    with pytest.raises(ValueError, match="M >= B"):
        info_nce(torch.rand(5, 4))


def test_negatives_to_ignore_with_extra_columns():
    index = ring_table()
    tids = torch.tensor([0, 12])
    cols = torch.tensor([0, 12, 1, 0, 13, 24])  # pairs, then: near 0, 0 itself, ...
    ig = negatives_to_ignore(tids, index.obj, index.view_dir, None, cols)
    assert ig.shape == (2, 6) and not ig.diagonal().any()
    assert ig[0].tolist() == [False, False, False, True, False, False]  # the same template
    ig = negatives_to_ignore(tids, index.obj, index.view_dir, 31.0, cols)
    # same object within 31 deg of the positive's view: 12 (another in-plane angle of view 0),
    # 1 (30 deg), 0, 13; template 24 is object 2
    assert ig[0].tolist() == [False, True, True, True, True, False]
    assert ig[1].tolist() == [True, False, True, True, True, False]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("hard")
    t = trainbanks.write(d / "t.h5", (1, 2), 32, level=1)
    q = trainbanks.write(d / "q.h5", (1, 2), 32, level=1, queries=True, seed=3)
    return str(t), str(q)


def test_training_with_hard_negatives_runs_and_differs(tmp_path, tiny):
    t, q = tiny
    runs = {}
    for k in (0, 3):
        out = tmp_path / f"run{k}"
        assert main(["--templates", t, "--queries", q, "--out", str(out), *FAST, "epochs=1",
                     "seed=0", f"hard_negatives={k}"]) == 0
        m = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
        runs[k] = [r["loss"] for r in m if r["kind"] == "train"]
        assert runs[k] and np.isfinite(runs[k]).all()
        cfg = json.loads((Path(out) / "config.json").read_text())["train"]
        assert cfg["hard_negatives"] == k
    # more negatives in the denominator: a larger loss at the first step (same weights, pairs)
    assert runs[3][0] > runs[0][0]


def test_hard_negatives_bad_config_exit_2(tmp_path, tiny, capsys):
    t, q = tiny
    base = ["--templates", t, "--queries", q, *FAST, "epochs=1"]
    assert main([*base, "--out", str(tmp_path / "a"), "hard_negatives=-1"]) == 2
    assert "hard_negatives=-1" in capsys.readouterr().err
    assert main([*base, "--out", str(tmp_path / "b"), "hard_negatives=2",
                 "model=base-global", "loss=triplet"]) == 2
    assert "hard_negatives are InfoNCE negatives" in capsys.readouterr().err
    assert not (tmp_path / "a" / "model.safetensors").exists()
