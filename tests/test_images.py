"""matcher.data.images: the one image reader (RGB, as stored, size only), errors naming the
file in the caller's error class."""

import numpy as np
import pytest
from PIL import Image

from matcher.data.images import read_hw, read_rgb, read_stored


class CallerError(ValueError):
    pass


def test_grey_rgba_and_16_bit_images(tmp_path):
    Image.fromarray(np.full((3, 5), 7, np.uint8)).save(tmp_path / "grey.png")
    Image.fromarray(np.full((3, 5, 4), 9, np.uint8), "RGBA").save(tmp_path / "rgba.png")
    Image.fromarray(np.full((3, 5), 4000, np.uint16)).save(tmp_path / "depth.png")
    for name, value in (("grey.png", 7), ("rgba.png", 9)):
        rgb = read_rgb(tmp_path / name)
        assert rgb.shape == (3, 5, 3) and rgb.dtype == np.uint8 and (rgb == value).all()
    depth = read_stored(tmp_path / "depth.png")
    assert depth.shape == (3, 5) and int(depth.max()) == 4000
    assert read_hw(tmp_path / "depth.png") == (3, 5)


@pytest.mark.parametrize("reader", [read_rgb, read_stored, read_hw])
def test_missing_and_unreadable_files_are_named_in_the_callers_error(tmp_path, reader):
    with pytest.raises(CallerError, match="none.png: image not found"):
        reader(tmp_path / "none.png", CallerError)
    with pytest.raises(CallerError, match="None: image not found"):
        reader(None, CallerError)
    (tmp_path / "text.png").write_text("not an image")
    with pytest.raises(CallerError, match="text.png: unreadable image"):
        reader(tmp_path / "text.png", CallerError)
