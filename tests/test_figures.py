"""matcher.evaluation.figures: colour map, heat overlay, qualitative grid, bar chart (Pillow)."""

import numpy as np
import pytest

from matcher.evaluation import figures as fg

Image = pytest.importorskip("PIL.Image")

LUMA = np.array([0.2126, 0.7152, 0.0722])


def _rng_image(h, w, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _row(correct=True, seed=0):
    heat = np.random.default_rng(seed).uniform(-1, 1, (25, 25))
    heat[:5] = np.nan
    return {"query": _rng_image(100, 120, seed), "gt_template": _rng_image(64, 64, seed + 1),
            "pred_template": _rng_image(224, 224, seed + 2), "heat": heat,
            "caption": f"obj 6  err 4.2 deg  score 0.71 ({seed})", "correct": correct}


def _load(path):
    return np.asarray(Image.open(path).convert("RGB"))


def test_colormap_endpoints_clipping_and_range():
    assert fg.colormap(-1.0).tolist() == fg.VIRIDIS_ANCHORS[0].tolist()
    assert fg.colormap(1.0).tolist() == fg.VIRIDIS_ANCHORS[-1].tolist()
    assert fg.colormap(-7.0).tolist() == fg.colormap(-1.0).tolist()
    assert fg.colormap(np.inf).tolist() == fg.colormap(1.0).tolist()
    assert fg.colormap(0.0, vmin=0.0, vmax=10.0).tolist() == fg.VIRIDIS_ANCHORS[0].tolist()
    with pytest.raises(ValueError, match="vmax > vmin"):
        fg.colormap(0.0, vmin=1.0, vmax=1.0)


def test_colormap_luminance_is_monotone():
    rgb = fg.colormap(np.linspace(-1, 1, 512)).astype(np.float64)
    assert rgb.shape == (512, 3) and fg.colormap(np.zeros(3)).dtype == np.uint8
    luma = rgb @ LUMA
    assert np.all(np.diff(luma) > -0.5)  # non-decreasing up to uint8 rounding
    assert luma[-1] - luma[0] > 150
    anchors = fg.VIRIDIS_ANCHORS @ LUMA
    assert np.all(np.diff(anchors) > 0)


def test_colormap_nan_is_grey_and_shape_kept():
    values = np.array([[0.0, np.nan, 1.0], [np.nan, -1.0, 0.5]])
    out = fg.colormap(values)
    assert out.shape == (2, 3, 3) and out.dtype == np.uint8
    assert out[0, 1].tolist() == list(fg.NAN_GREY) == out[1, 0].tolist()
    assert out[0, 0].tolist() != list(fg.NAN_GREY)


def test_heat_overlay_blocks_alpha_and_nan():
    image = _rng_image(60, 80)
    heat = np.full((5, 4), 0.0)
    heat[1, 2] = 1.0
    heat[3, 0] = np.nan
    out = fg.heat_overlay(image, heat, alpha=1.0)
    assert out.shape == image.shape and out.dtype == np.uint8
    # cell (i, j) covers rows [12 i, 12 i + 12) and columns [20 j, 20 j + 20)
    assert out[18, 50].tolist() == fg.colormap(1.0).tolist()
    assert np.all(out[12:24, 40:60] == fg.colormap(1.0))  # the whole block: nearest neighbour
    assert out[42, 10].tolist() == (image[42, 10] // 2).tolist()  # NaN: image darkened by half
    assert out[6, 10].tolist() == fg.colormap(0.0).tolist()
    assert np.array_equal(fg.heat_overlay(image, np.zeros((5, 4)), alpha=0.0), image)
    half = fg.heat_overlay(image, heat, alpha=0.5)[18, 50].astype(float)
    assert np.allclose(half, (image[18, 50] + fg.colormap(1.0).astype(float)) / 2, atol=1)


@pytest.mark.parametrize("image, heat", [(np.zeros((8, 8), np.uint8), np.zeros((2, 2))),
                                         (np.zeros((8, 8, 3), np.float32), np.zeros((2, 2))),
                                         (np.zeros((8, 8, 3), np.uint8), np.zeros((2, 2, 2)))])
def test_heat_overlay_rejects_bad_inputs(image, heat):
    with pytest.raises(ValueError):
        fg.heat_overlay(image, heat)


def _expected_size(n_rows, tile, title):
    width = 2 * fg.MARGIN + 4 * tile + 3 * fg.GAP
    height = (2 * fg.MARGIN + (fg.TITLE_H if title else 0) + fg.HEADER_H
              + n_rows * tile + n_rows * fg.CAPTION_H + (n_rows - 1) * fg.ROW_GAP + fg.LEGEND_H)
    return width, height


@pytest.mark.parametrize("tile, title", [(64, None), (128, "split 1")])
def test_qualitative_grid_layout_and_frames(tmp_path, tile, title):
    rows = [_row(True, 0), _row(False, 10), _row(True, 20)]
    path = fg.qualitative_grid(rows, tmp_path / "sub" / "dir" / "grid.png", tile=tile,
                               title=title)
    assert path == tmp_path / "sub" / "dir" / "grid.png" and path.is_file()
    img = _load(path)
    assert (img.shape[1], img.shape[0]) == _expected_size(3, tile, title)
    assert fg.grid_size(3, tile, title) == _expected_size(3, tile, title)
    assert img[2, 2].tolist() == list(fg.BACKGROUND)
    x = fg.MARGIN + 2 * (tile + fg.GAP)  # left edge of the retrieved tile
    for i, row in enumerate(rows):
        y = fg.MARGIN + (fg.TITLE_H if title else 0) + fg.HEADER_H
        y += i * (tile + fg.CAPTION_H + fg.ROW_GAP)
        mid, f = tile // 2, fg.FRAME // 2  # middle of each side of the frame
        frame = [img[y + mid, x - f - 1], img[y - f - 1, x + mid], img[y + mid, x + tile + f],
                 img[y + tile + f, x + mid]]
        for r, g, b in (p.astype(int) for p in frame):
            if row["correct"]:
                assert g > r + 80 and g > b + 80
            else:
                assert r > g + 80 and r > b + 80
        # the retrieved tile is the resized template (not covered by the frame)
        assert not np.all(img[y:y + tile, x:x + tile] == img[y + 1, x + 1])


def test_qualitative_grid_heat_column_uses_the_colour_map(tmp_path):
    row = _row()
    row["heat"] = np.ones((4, 4))
    row["pred_template"] = np.zeros((64, 64, 3), np.uint8)
    img = _load(fg.qualitative_grid([row], tmp_path / "g.png", tile=64))
    x, y = fg.MARGIN + 3 * (64 + fg.GAP), fg.MARGIN + fg.HEADER_H
    expected = np.rint(0.6 * fg.colormap(1.0)).astype(int)
    assert np.abs(img[y + 32, x + 32].astype(int) - expected).max() <= 1


@pytest.mark.parametrize("mutate, message", [
    (lambda rows: rows[1].pop("heat"), r"rows\[1\].*'heat'"),
    (lambda rows: rows[0].pop("correct"), r"rows\[0\].*'correct'"),
    (lambda rows: rows[1].__setitem__("query", np.zeros((8, 8), np.uint8)),
     r"rows\[1\]\['query'\]"),
    (lambda rows: rows[0].__setitem__("gt_template", np.zeros((8, 8, 4), np.uint8)),
     r"rows\[0\]\['gt_template'\]"),
    (lambda rows: rows[1].__setitem__("pred_template", np.zeros((8, 8, 3))),
     r"rows\[1\]\['pred_template'\].*uint8"),
    (lambda rows: rows[0].__setitem__("heat", np.zeros(5)), r"rows\[0\]\['heat'\]"),
    (lambda rows: rows[1].__setitem__("caption", 3), r"rows\[1\]\['caption'\]"),
])
def test_qualitative_grid_errors_name_row_and_key(tmp_path, mutate, message):
    rows = [_row(True, 0), _row(False, 1)]
    mutate(rows)
    with pytest.raises(ValueError, match=message):
        fg.qualitative_grid(rows, tmp_path / "g.png")
    assert not (tmp_path / "g.png").exists()


def test_qualitative_grid_rejects_empty_rows(tmp_path):
    with pytest.raises(ValueError, match="at least one row"):
        fg.qualitative_grid([], tmp_path / "g.png")


def _bar_widths(img, colour):
    """Per horizontal run of rows containing ``colour``: the largest count of such pixels."""
    counts = np.all(img == colour, axis=2).sum(axis=1)
    widths, current = [], 0
    for c in counts:
        if c:
            current = max(current, c)
        elif current:
            widths.append(current)
            current = 0
    return widths + ([current] if current else [])


def test_bar_chart_flat_bar_lengths_proportional(tmp_path):
    path = fg.bar_chart({"obj 1": 25.0, "obj 2": 50.0}, tmp_path / "a" / "bars.png", "Acc15")
    img = _load(path)
    assert img.shape[2] == 3 and img[1, 1].tolist() == list(fg.BACKGROUND)
    w25, w50 = _bar_widths(img, fg.BAR_COLORS[0])
    assert abs(w50 - 2 * w25) <= 1
    assert (w25, w50) == (fg.bar_length(25.0), fg.bar_length(50.0)) == (105, 210)
    rows = np.all(img == fg.BAR_COLORS[0], axis=2).any(axis=1).sum()
    assert rows == 2 * fg.BAR_H


def test_bar_chart_grouped_with_legend(tmp_path):
    values = {"obj 6": {"local": 25.0, "global": 50.0}, "obj 8": {"local": 100.0, "global": 0.0},
              "obj 9": {"local": float("nan"), "global": 130.0}}
    img = _load(fg.bar_chart(values, tmp_path / "g.png", "grouped", vmax=100.0))
    local, glob = (_bar_widths(img, c) for c in fg.BAR_COLORS[:2])
    # first run: the legend swatch; then bars (NaN draws none, 130 is clipped at vmax)
    assert local[1:] == [fg.bar_length(25.0), fg.BAR_AREA_W]
    assert glob[1:] == [fg.bar_length(50.0), fg.BAR_AREA_W]
    assert local[0] == glob[0] == 14


def test_bar_chart_vmax_and_errors(tmp_path):
    img = _load(fg.bar_chart({"a": 0.5, "b": 1.0}, tmp_path / "v.png", "t", xlabel="x", vmax=1.0))
    assert _bar_widths(img, fg.BAR_COLORS[0]) == [fg.BAR_AREA_W // 2, fg.BAR_AREA_W]
    with pytest.raises(ValueError):
        fg.bar_chart({"a": 1.0, "b": {"s": 2.0}}, tmp_path / "x.png", "mixed")
    with pytest.raises(ValueError):
        fg.bar_chart({}, tmp_path / "x.png", "empty")
