"""The one image augmentation (posekit.augment): seeded, opt-in JPEG, and the training's
parameters (matcher.training.pairs)."""

import numpy as np
import pytest

from posekit.augment import DEFAULTS, augment, jpeg


def _smooth(n=64):
    y, x = np.mgrid[0:n, 0:n]
    return np.stack([x * 4, y * 4, (x + y) * 2], -1).astype(np.uint8)  # smooth: JPEG-friendly


def test_augmentations_are_seeded():
    rgb = np.random.default_rng(0).integers(0, 255, (32, 32, 3), dtype=np.uint8)
    a = augment(rgb, np.random.default_rng(5))
    b = augment(rgb, np.random.default_rng(5))
    assert np.array_equal(a, b) and a.shape == rgb.shape and a.dtype == np.uint8
    assert not np.array_equal(a, augment(rgb, np.random.default_rng(6)))


def test_probability_zero_is_the_identity():
    rgb = _smooth(32)
    assert np.array_equal(augment(rgb, np.random.default_rng(1), {"p": 0.0}), rgb)


def test_jpeg_augmentation_is_opt_in_and_leaves_the_other_draws_alone():
    rgb = _smooth()
    off = augment(rgb, np.random.default_rng(5), {"p": 1.0})
    on = augment(rgb, np.random.default_rng(5), {"p": 1.0, "jpeg_quality": [10, 10]})
    # the same draws up to the JPEG step: the JPEG of the plain result at quality 10
    assert np.array_equal(on, jpeg(off, 10)) and not np.array_equal(on, off)
    assert np.array_equal(augment(rgb, np.random.default_rng(5), {"p": 1.0, "jpeg_quality": []}),
                          off)
    # quality 10 costs detail (8x8 blocks): a larger error than quality 90's
    err = {q: np.abs(jpeg(off, q).astype(int) - off).mean() for q in (10, 90)}
    assert err[10] > 2 * err[90]


def test_noise_grows_with_its_bound():
    """Only the noise on (p = 1, no filter has an effect on a flat grey image): the spread of
    the result follows noise_max (sigma drawn in [0, noise_max] grey levels)."""
    grey = np.full((64, 64, 3), 128, np.uint8)
    spread = {}
    for noise in (2.0, 20.0):
        outs = [augment(grey, np.random.default_rng(s), {"p": 1.0, "noise_max": noise,
                                                         "blur_max_px": 0.0})
                for s in range(20)]
        spread[noise] = float(np.mean([o.astype(float).std() for o in outs]))
    assert 0.3 < spread[2.0] < 2.0 and spread[20.0] > 4 * spread[2.0]


def test_training_parameters():
    torch = pytest.importorskip("torch")  # noqa: F841  (matcher.training needs it)
    from matcher.training.pairs import training_augment_params

    params = training_augment_params(0.5, 0.02)
    assert set(params) == set(DEFAULTS)
    assert params["p"] == 0.5 and params["noise_max"] == pytest.approx(5.1)
    rgb = _smooth(32)
    assert np.array_equal(augment(rgb, np.random.default_rng(0),
                                  training_augment_params(0.0, 0.0)), rgb)
    a = augment(rgb, np.random.default_rng([1, 2, 3]), training_augment_params(1.0, 0.02))
    b = augment(rgb, np.random.default_rng([1, 2, 3]), training_augment_params(1.0, 0.02))
    assert np.array_equal(a, b) and not np.array_equal(a, rgb)
