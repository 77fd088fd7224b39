"""Training validation searches with the evaluation's SearchIndex (float32 torch backend): the
same top-1 templates as the training scores' own Sim / Sim* / cosine."""

import pytest

torch = pytest.importorskip("torch")

from matcher.search.scoring import SIM_STAR  # noqa: E402
from matcher.training.validation import _search_index, pair_scores  # noqa: E402


class _Model:
    def __init__(self, is_global):
        self.is_global = is_global


@pytest.mark.parametrize("is_global, score", [(False, "sim"), (False, "sim_star"),
                                              (True, "sim")])
def test_validation_search_picks_the_training_scores_argmax(is_global, score):
    g = torch.Generator().manual_seed(3)
    shape = (16,) if is_global else (16, 8, 8)
    tf, fq = torch.randn(300, *shape, generator=g), torch.randn(60, *shape, generator=g)
    tm = None if is_global else (torch.rand(300, 32, 32, generator=g) > 0.5).float()
    model = _Model(is_global)
    want = pair_scores(model, fq, tf, tm, {"score": score}).argmax(1).numpy()
    index = _search_index(model, tf, tm, "cpu")
    got = index.topk(fq.numpy(), 1,
                     scoring=SIM_STAR.replace(use_occlusion=score == "sim_star"))
    assert index.backend == "torch" and (got.rows[:, 0] == want).all()
