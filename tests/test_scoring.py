"""The search's Scoring: delta's range, the checkpoint's default, the ablation rows derived
from the run's scoring."""

import math

import pytest

from matcher.evaluation.evaluator import ablation_variants
from matcher.search.scoring import (
    DEFAULT_DELTA,
    SIM_STAR,
    Scoring,
    check_delta,
    checkpoint_scoring,
)


@pytest.mark.parametrize("bad", [-0.1, 1.0, 1.5, math.nan, math.inf])
def test_a_delta_outside_zero_one_is_refused_naming_where_it_came_from(bad):
    with pytest.raises(ValueError, match=r"^delta .*: Sim\*'s occlusion threshold is a cosine"):
        Scoring(bad)
    with pytest.raises(ValueError, match=r"^--delta "):
        check_delta(bad, "--delta")


def test_scoring_is_frozen_checked_and_replaced_with_checks():
    s = Scoring(0.3)
    assert (s.delta, s.use_mask, s.use_occlusion) == (0.3, True, True)
    with pytest.raises(AttributeError):
        s.delta = 0.5
    assert s.replace(use_mask=False) == Scoring(0.3, use_mask=False)
    with pytest.raises(ValueError, match="delta 2"):
        s.replace(delta=2)
    with pytest.raises(TypeError, match="use_mask"):
        Scoring(0.3, use_mask=1)
    assert SIM_STAR == Scoring(DEFAULT_DELTA) and Scoring(0).delta == 0.0
    assert s.as_dict() == {"delta": 0.3, "use_mask": True, "use_occlusion": True}


def test_the_checkpoints_delta_is_the_default_scoring():
    assert checkpoint_scoring({}) == SIM_STAR
    assert checkpoint_scoring({"search": {}}) == SIM_STAR
    assert checkpoint_scoring({"search": {"delta": 0.35}}) == Scoring(0.35)
    for bad in (7, "x", None, math.nan):
        with pytest.raises(ValueError, match="search.delta"):
            checkpoint_scoring({"search": {"delta": bad}})
    with pytest.raises(ValueError, match="search"):
        checkpoint_scoring({"search": 0.3})


def test_ablation_rows_derive_from_the_runs_scoring():
    base = Scoring(0.35)
    rows = {v.name: v.scoring for v in ablation_variants(base, [0.0, 0.35, 0.4])}
    assert rows == {"Sim* (M, O)": base,
                    "no O (Sim)": Scoring(0.35, use_occlusion=False),
                    "no M": Scoring(0.35, use_mask=False),
                    "no M, no O": Scoring(0.35, use_mask=False, use_occlusion=False),
                    "delta=0": Scoring(0.0), "delta=0.4": Scoring(0.4)}  # 0.35 once, as base
