"""BOP writers (``posekit.bop.write``) read back by independent readers: PNG by Pillow,
PLY and models_info by the project's BOP readers; gt_info numbers against counted masks."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from PIL import Image

from posekit.bop.io import read_models_info, read_ply
from posekit.bop.write import (
    gt_info_entry,
    models_info_entry,
    png_bytes,
    write_json,
    write_ply,
)


@pytest.mark.parametrize("shape, dtype", [((7, 5, 3), np.uint8), ((4, 9), np.uint8),
                                          ((6, 3), np.uint16)])
def test_png_reads_back_exactly_with_pillow(shape, dtype):
    a = np.random.default_rng(0).integers(0, np.iinfo(dtype).max, shape, dtype=dtype)
    b = np.asarray(Image.open(io.BytesIO(png_bytes(a))))
    assert b.dtype == dtype and np.array_equal(a, b)


def test_png_refuses_other_layouts():
    with pytest.raises(ValueError, match="float"):
        png_bytes(np.zeros((4, 4), np.float32))
    with pytest.raises(ValueError, match="uint16"):
        png_bytes(np.zeros((4, 4, 3), np.uint16))


def test_ply_and_models_info_round_trip(tmp_path):
    v = np.array([[0, 0, 0], [10, 0, 0], [0, 20, 0], [0, 0, 30]], float)
    f = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]])
    write_ply(tmp_path / "obj_000007.ply", v, f)
    mesh = read_ply(tmp_path / "obj_000007.ply")
    np.testing.assert_allclose(mesh.vertices_mm, v)
    np.testing.assert_array_equal(mesh.faces, f)
    sym = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    write_json(tmp_path / "models_info.json", {7: models_info_entry(v, 36.0, sym)})
    info = read_models_info(tmp_path / "models_info.json")[7]
    assert info["diameter"] == 36.0 and info["size_z"] == 30.0 and info["min_x"] == 0.0
    assert info["symmetries_continuous"] == sym["symmetries_continuous"]
    assert json.loads((tmp_path / "models_info.json").read_text()).keys() == {"7"}


def test_gt_info_counts_and_boxes():
    mask = np.zeros((10, 12), np.uint8)
    mask[2:6, 3:9] = 1  # 24 px, box (3, 2, 6, 4)
    visib = mask.copy()
    visib[2:6, 3:5] = 0  # 16 px visible, box (5, 2, 4, 4)
    depth = np.ones((10, 12))
    depth[2, 3] = 0
    e = gt_info_entry(mask, visib, depth)
    assert e["bbox_obj"] == [3, 2, 6, 4] and e["bbox_visib"] == [5, 2, 4, 4]
    assert (e["px_count_all"], e["px_count_visib"], e["px_count_valid"]) == (24, 16, 23)
    assert e["visib_fract"] == pytest.approx(16 / 24)
    assert gt_info_entry(np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 3)))["bbox_obj"] == \
        [-1, -1, -1, -1]
