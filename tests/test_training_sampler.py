"""Object-grouped batches and the negatives a pair ignores (matcher.training.sampler)."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import trainbanks  # noqa: E402

from matcher.nets import checkpoint as ckpt  # noqa: E402
from matcher.training.cli import main  # noqa: E402
from matcher.training.config import ConfigError, resolve  # noqa: E402
from matcher.training.config import check as check_config  # noqa: E402
from matcher.training.losses import info_nce  # noqa: E402
from matcher.training.sampler import ObjectBatchSampler, negatives_to_ignore  # noqa: E402

torch.set_num_threads(2)
FAST = ["input_size=32", "batch_size=8", "warmup_iters=2", "progress=false", "log_every=1"]


def pair_objects(seed=0, objects=30):
    counts = np.random.default_rng(seed).integers(3, 20, objects)
    return np.repeat(np.arange(100, 100 + objects), counts)


# ------------------------------------------------------------------ the sampler
def test_every_pair_once_per_epoch_in_object_groups():
    objs = pair_objects()
    s = ObjectBatchSampler(objs, 32, 4, seed=1)
    for epoch in (0, 1):
        s.set_epoch(epoch)
        batches = list(s)
        assert len(batches) == len(s)
        flat = np.concatenate(batches)
        # each pair at most once; all but a last group smaller than 2 pairs are used
        assert len(np.unique(flat)) == len(flat) >= len(objs) - 1
        assert max(map(len, batches)) <= 32
        # groups of ~8 pairs per object: far fewer objects per batch than random batches
        per_batch = [len(np.unique(objs[b])) for b in batches[:-1]]
        assert np.mean(per_batch) <= 6
        rng = np.random.default_rng(0)
        random_batches = [len(np.unique(objs[rng.choice(len(objs), 32, False)]))
                          for _ in range(20)]
        assert np.mean(random_batches) > 2 * np.mean(per_batch)


def test_deterministic_per_seed_and_epoch_and_differs_across_epochs():
    objs = pair_objects()
    a, b = ObjectBatchSampler(objs, 32, 4, seed=1), ObjectBatchSampler(objs, 32, 4, seed=1)
    assert [x.tolist() for x in a._batches] == [x.tolist() for x in b._batches]
    first = [list(x) for x in a]
    a.set_epoch(1)
    assert [list(x) for x in a] != first
    c = ObjectBatchSampler(objs, 32, 4, seed=2)
    assert [list(x) for x in c] != first


def test_skip_batches_once_and_processes_take_disjoint_batches():
    objs = pair_objects()
    s = ObjectBatchSampler(objs, 32, 4, seed=1)
    full = [list(x) for x in s]
    s.skip_batches = 3
    assert [list(x) for x in s] == full[3:]
    assert [list(x) for x in s] == full  # the skip applies once
    r0, r1 = (ObjectBatchSampler(objs, 32, 4, seed=1, world=2, rank=r) for r in (0, 1))
    b0, b1 = list(r0), list(r1)
    assert len(b0) == len(b1)
    assert not set(np.concatenate(b0).tolist()) & set(np.concatenate(b1).tolist())


def test_bad_group_size_is_refused():
    with pytest.raises(ValueError, match="batch_objects=9"):
        ObjectBatchSampler(pair_objects(), 16, 9)
    with pytest.raises(ValueError, match="batch_objects=0"):
        ObjectBatchSampler(pair_objects(), 16, 0)


# ------------------------------------------------------------------ ignored negatives
def test_ignored_negatives_known_answer():
    # templates 0..3: object 1 at 0, 5 and 40 deg about z, object 2 at 0 deg
    ang = np.radians([0.0, 5.0, 40.0, 0.0])
    view_dir = np.stack([np.sin(ang), np.zeros(4), np.cos(ang)], 1)
    obj = np.array([1, 1, 1, 2])
    tids = torch.tensor([0, 1, 2, 3, 0])
    plain = negatives_to_ignore(tids, obj, view_dir, None).numpy()
    expected = np.zeros((5, 5), bool)
    expected[0, 4] = expected[4, 0] = True  # the same template is never a negative
    assert (plain == expected).all()
    near = negatives_to_ignore(tids, obj, view_dir, 10.0).numpy()
    for i, j in ((0, 1), (1, 0), (1, 4), (4, 1)):  # 5 deg apart, same object
        expected[i, j] = True
    assert (near == expected).all()  # 40 deg and the other object stay negatives
    assert negatives_to_ignore(torch.tensor([0, 2, 3]), obj, view_dir, 10.0) is None


def test_info_nce_with_ignored_entries_equals_the_loss_without_them():
    torch.manual_seed(0)
    scores = torch.randn(4, 4)
    ignore = torch.zeros(4, 4, dtype=torch.bool)
    ignore[0, 2] = True
    loss = info_nce(scores, 0.1, True, ignore)
    logits = scores / 0.1
    row0 = -(logits[0, 0] - torch.logsumexp(logits[0, [1, 3]], 0))
    rest = [-(logits[i, i] - torch.logsumexp(logits[i, [j for j in range(4) if j != i]], 0))
            for i in (1, 2, 3)]
    assert torch.allclose(loss, (row0 + sum(rest)) / 4)
    assert torch.allclose(info_nce(scores, 0.1, True, None), info_nce(scores, 0.1, True))
    bad = ignore.clone()
    bad[1, 1] = True
    with pytest.raises(ValueError, match="False diagonal"):
        info_nce(scores, 0.1, True, bad)


def test_config_ranges_name_the_key():
    for pair in ("batch_objects=-1", "negative_min_deg=-5", "batch_objects=1.5"):
        with pytest.raises(ConfigError, match=pair.split("=")[0]):
            check_config(resolve(None, [pair]))


# ------------------------------------------------------------------ in the loop
@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("tiny_grouped")
    t = trainbanks.write(d / "t.h5", (1, 2, 3), 32, level=1)
    q = trainbanks.write(d / "q.h5", (1, 2, 3), 32, level=1, queries=True, seed=3)
    return str(t), str(q)


def test_grouped_training_resumes_mid_epoch_like_uninterrupted(tmp_path, tiny):
    t, q = tiny
    common = ["--templates", t, "--queries", q, *FAST, "epochs=2", "batch_objects=2",
              "negative_min_deg=20"]
    assert main(common + ["--out", str(tmp_path / "a")]) == 0
    assert main(common + ["--out", str(tmp_path / "b"), "max_steps=2"]) == 0
    assert main(common + ["--out", str(tmp_path / "b"), "--resume", "max_steps=null"]) == 0
    assert trainbanks.same_outputs(tmp_path / "a", tmp_path / "b", 32)
    sa = torch.load(tmp_path / "a" / "state.pt", weights_only=True)
    sb = torch.load(tmp_path / "b" / "state.pt", weights_only=True)
    assert sa["step"] == sb["step"] > 2
    assert ckpt.read_config(tmp_path / "a")["train"]["batch_objects"] == 2


def test_grouping_too_coarse_for_the_batch_exits_2(tmp_path, tiny, capsys):
    t, q = tiny
    assert main(["--templates", t, "--queries", q, *FAST, "epochs=1", "batch_objects=5",
                 "--out", str(tmp_path / "o")]) == 2
    assert "batch_objects=5" in capsys.readouterr().err
