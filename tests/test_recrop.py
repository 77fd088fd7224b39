"""matcher.recrop: bbox crops of template banks (the T-LESS template crop)."""

import numpy as np
import pytest

pytest.importorskip("tqdm")

import trainbanks  # noqa: E402

from matcher.data.cli import recrop_main as main  # noqa: E402
from posekit.geometry.crops import warp_points  # noqa: E402
from template_bank import Bank, validate_bank  # noqa: E402


def test_recrop_fills_the_crop_and_keeps_the_geometry(tmp_path):
    src = trainbanks.write(tmp_path / "t.h5", (1, 2), 48, level=1)
    dst = tmp_path / "c.h5"
    assert main([str(src), str(dst), "--size", "32", "--quiet"]) == 0
    assert validate_bank(dst) == []
    with Bank(src) as a, Bank(dst) as b:
        assert len(a) == len(b) and b.image_size == (32, 32)
        assert b.config["recrop"]["method"] == "bbox"
        np.testing.assert_array_equal(a.read("R_m2c"), b.read("R_m2c"))
        mask = b.read("mask")
        for m in mask:  # the square is the box's longer side: the mask touches two borders
            ys, xs = np.nonzero(m)
            assert (xs.min() == 0 and xs.max() == 31) or (ys.min() == 0 and ys.max() == 31)
        for m in mask:  # and the box is centred in the crop
            ys, xs = np.nonzero(m)
            assert abs((xs.min() + xs.max()) / 2 - 15.5) <= 1.0
            assert abs((ys.min() + ys.max()) / 2 - 15.5) <= 1.0
        # a mask pixel of the crop maps back through K_a K_b^-1 onto a mask pixel of the source
        K_a, K_b = a.read("K"), b.read("K")
        src_mask = a.read("mask")
        for i in range(0, len(a), 5):
            ys, xs = np.nonzero(mask[i])
            uv = warp_points(K_a[i] @ np.linalg.inv(K_b[i]), np.stack([xs, ys], 1).astype(float))
            u, v = np.clip(np.round(uv).astype(int), 0, 47).T
            assert src_mask[i][v, u].mean() > 0.97
        assert b.read("mask").sum() > a.read("mask").sum() * (32 / 48) ** 2  # zoomed in


def test_recrop_bad_input(tmp_path, capsys):
    q = trainbanks.write(tmp_path / "q.h5", (1,), 32, level=1, queries=True)
    assert main([str(q), str(tmp_path / "o.h5"), "--size", "32"]) == 2
    assert "not templates" in capsys.readouterr().err
    assert not (tmp_path / "o.h5").exists()


def test_templates_clipped_by_the_render_box_are_named(tmp_path, capsys):
    """A template whose object touches the border was clipped by the render box: its box crop is
    of the clipped object, which a photo's box crop of the whole object does not match."""
    from template_bank import save_bank

    rows = trainbanks.render_rows((1, 2), 32, level=1)
    rows["mask"][:3, :, :2] = 1  # object 1: three templates reach the left border
    rows["depth_mm"][:3, :, :2] = 400.0
    src = tmp_path / "t.h5"
    save_bank(src, "templates", trainbanks.bankgen.objects((1, 2)), rows, config={},
              producer="test")
    assert main([str(src), str(tmp_path / "c.h5"), "--size", "32", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "object 1: 3 of" in err and "box_side_mm" in err and "object 2" not in err
