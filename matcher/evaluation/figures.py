"""Report figures, numpy + Pillow only: :func:`colormap` (viridis-like, NaN grey),
:func:`heat_overlay` (per-cell similarity grid, NaN = outside the template mask, blended over an
image as nearest-neighbour blocks), :func:`qualitative_grid` (query / ground-truth template /
retrieved template / similarity rows, green or red frame: correct or not) and :func:`bar_chart`
(horizontal bars, flat or grouped). Pillow is imported where it draws; text uses
``ImageFont.load_default`` (offline), at :data:`TEXT_SIZE` px where it has FreeType (Pillow >=
10.1), else the bitmap font. The layout constants are part of the API (tests use them).
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import lru_cache
from pathlib import Path

import numpy as np

# Viridis-like map: 9 anchors sampled at equal steps from matplotlib's "viridis" (van der Walt &
# Smith 2015), linearly interpolated in RGB. Dark purple (vmin) -> blue -> green -> yellow (vmax);
# the luminance rises monotonically, so the map also reads in grey scale and for colour-blind eyes.
VIRIDIS_ANCHORS = np.array(
    [[68, 1, 84], [71, 44, 122], [59, 81, 139], [44, 113, 142], [33, 144, 141],
     [39, 173, 129], [92, 200, 99], [170, 220, 50], [253, 231, 37]], dtype=np.float64)
NAN_GREY = (128, 128, 128)
BACKGROUND = (255, 255, 255)
TEXT_COLOR = (25, 25, 25)
TEXT_SIZE = 14
TITLE_SIZE = 18
# qualitative_grid layout, pixels. Width = 2*MARGIN + 4*tile + 3*GAP; height: see grid_size.
MARGIN = 16  # white border on all four sides
GAP = 12  # horizontal gap between tiles (the frame lies inside it)
FRAME = 4  # width of the green/red frame, drawn just outside the retrieved tile
TITLE_H = 30  # title strip (only when a title is given)
HEADER_H = 44  # column labels, up to two lines
CAPTION_H = 26  # caption strip under each row of tiles
ROW_GAP = 10  # between a caption and the next row
LEGEND_H = 34  # colour scale under the last row
COLUMNS = ("query", "ground-truth template", "retrieved template", "similarity (retrieved)")
IMAGE_KEYS = ("query", "gt_template", "pred_template")
CORRECT_COLOR = (30, 170, 70)
WRONG_COLOR = (215, 40, 40)
# bar_chart layout, pixels
BAR_H = 18  # thickness of one bar
BAR_SPACING = 3  # between the bars of one group
GROUP_GAP = 12  # between groups (or between bars of a flat chart)
BAR_AREA_W = 420  # length of a bar at vmax
VALUE_W = 64  # room right of the bar area for the printed values
GRID_COLOR = (225, 225, 225)
BAR_COLORS = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
              (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207))


def colormap(values, vmin: float = -1.0, vmax: float = 1.0) -> np.ndarray:
    """Colours ``(..., 3)`` uint8 of ``values`` on :data:`VIRIDIS_ANCHORS`; clipped to
    ``[vmin, vmax]``, NaN -> :data:`NAN_GREY`."""
    if not vmax > vmin:
        raise ValueError(f"colormap needs vmax > vmin, got vmin={vmin}, vmax={vmax}")
    v = np.asarray(values, dtype=np.float64)
    nan = np.isnan(v)
    t = np.clip((np.where(nan, vmin, v) - vmin) / (vmax - vmin), 0.0, 1.0)
    x = t * (len(VIRIDIS_ANCHORS) - 1)
    f = (x - (i := np.minimum(x.astype(np.int64), len(VIRIDIS_ANCHORS) - 2)))[..., None]
    out = np.rint(VIRIDIS_ANCHORS[i] * (1.0 - f) + VIRIDIS_ANCHORS[i + 1] * f).astype(np.uint8)
    out[nan] = NAN_GREY
    return out


def _check_image(image, what: str) -> np.ndarray:
    if not (isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3
            and image.shape[2] == 3 and image.size > 0):
        got = getattr(image, "dtype", type(image).__name__), getattr(image, "shape", "")
        raise ValueError(f"{what} must be a uint8 (H, W, 3) RGB array, got {got[0]} {got[1]}")
    return image


def _check_heat(heat, what: str) -> np.ndarray:
    h = np.asarray(heat)
    if h.ndim != 2 or h.size == 0 or not np.issubdtype(h.dtype, np.number):
        raise ValueError(f"{what} must be a non-empty 2-D float array, got {h.dtype} {h.shape}")
    return h.astype(np.float64)


def heat_overlay(image: np.ndarray, heat: np.ndarray, alpha: float = 0.6, *,
                 vmin: float = -1.0, vmax: float = 1.0) -> np.ndarray:
    """``heat`` (h, w) blended over ``image`` (H, W, 3) uint8 -> (H, W, 3) uint8: cell (i, j) is
    the block of pixels with ``y * h // H == i``, ``x * w // W == j``, coloured
    ``(1 - alpha) * image + alpha * colormap(heat)``; NaN cells show the image darkened by half."""
    image = _check_image(image, "image")
    heat = _check_heat(heat, "heat")
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    (H, W), (h, w) = image.shape[:2], heat.shape
    cells = heat[(np.arange(H) * h // H)[:, None], (np.arange(W) * w // W)[None, :]]
    blended = np.rint((1 - alpha) * image + alpha * colormap(cells, vmin, vmax)).astype(np.uint8)
    return np.where(np.isnan(cells)[..., None], image // 2, blended)


@lru_cache(maxsize=8)
def _font(size: int):
    from PIL import ImageFont
    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError, ImportError):  # Pillow < 10.1 or without FreeType
        return ImageFont.load_default()


def _width(text: str, font) -> int:
    left, _, right, _ = font.getbbox(text)
    return right - left


def _text(draw, x, y, text, font, anchor="lt", fill=TEXT_COLOR) -> None:
    """``text`` placed by ``anchor``: l/m/r at ``x``, t/m (box of "Ag": one baseline) at ``y``."""
    left, _, right, _ = font.getbbox(text)
    _, top, _, bottom = font.getbbox("Ag")
    dx = {"l": left, "m": (left + right) / 2, "r": right}[anchor[0]]
    dy = {"t": top, "m": (top + bottom) / 2}[anchor[1]]
    draw.text((round(x - dx), round(y - dy)), text, fill=fill, font=font)


def _title(draw, title: str, width: int) -> None:
    big = _font(TITLE_SIZE)
    _text(draw, width / 2, MARGIN + TITLE_H / 2 - 4, _fit_text(title, big, width - 2 * MARGIN),
          big, "mm")


def _fit_text(text: str, font, max_w: int) -> str:
    if _width(text, font) <= max_w:
        return text
    while text and _width(text + "...", font) > max_w:
        text = text[:-1]
    return text + "..."


def _wrap(text: str, font, max_w: int) -> list[str]:
    """The words of ``text`` greedily on at most two lines of ``max_w`` px."""
    lines: list[str] = []
    for word in text.split():
        if lines and (len(lines) == 2 or _width(f"{lines[-1]} {word}", font) <= max_w):
            lines[-1] += " " + word
        else:
            lines.append(word)
    return [_fit_text(line, font, max_w) for line in lines]


def _tile(image: np.ndarray, tile: int, heat: np.ndarray | None = None) -> np.ndarray:
    """``image`` resized (aspect kept, Lanczos) to fit ``tile x tile``, ``heat`` overlaid at that
    size (blocks stay sharp), centred on white."""
    from PIL import Image
    s = tile / max(image.shape[:2])
    size = (max(1, round(image.shape[1] * s)), max(1, round(image.shape[0] * s)))
    image = np.asarray(Image.fromarray(image).resize(size, Image.Resampling.LANCZOS))
    if heat is not None:
        image = heat_overlay(image, heat)
    out = np.full((tile, tile, 3), BACKGROUND, dtype=np.uint8)
    y, x = (tile - size[1]) // 2, (tile - size[0]) // 2
    out[y:y + size[1], x:x + size[0]] = image
    return out


def grid_size(n_rows: int, tile: int = 128, title: str | None = None) -> tuple[int, int]:
    """(width, height) in pixels of a :func:`qualitative_grid` image."""
    height = (2 * MARGIN + (TITLE_H if title else 0) + HEADER_H
              + n_rows * (tile + CAPTION_H + ROW_GAP) - ROW_GAP + LEGEND_H)
    return 2 * MARGIN + 4 * tile + 3 * GAP, height


def _validated_rows(rows) -> list[dict]:
    if len(rows) == 0:
        raise ValueError("qualitative_grid needs at least one row")
    out = []
    for i, row in enumerate(rows):
        if not isinstance(row, Mapping):
            raise ValueError(f"rows[{i}] must be a dict, got {type(row).__name__}")
        for key in (*IMAGE_KEYS, "heat", "caption", "correct"):
            if key not in row:
                raise ValueError(f"rows[{i}] is missing key {key!r}")
        r = {key: _check_image(row[key], f"rows[{i}][{key!r}]") for key in IMAGE_KEYS}
        r["heat"] = _check_heat(row["heat"], f"rows[{i}]['heat']")
        for key, kind, name in (("caption", str, "str"), ("correct", bool | np.bool_, "bool")):
            if not isinstance(row[key], kind):
                raise ValueError(f"rows[{i}][{key!r}] must be a {name}")
            r[key] = row[key]
        out.append(r)
    return out


def qualitative_grid(rows, path, tile: int = 128, title: str | None = None) -> Path:
    """Save a PNG grid, one row per dict of ``rows``, columns :data:`COLUMNS` -> ``path``; size
    :func:`grid_size`. The heat map is overlaid on the retrieved template (alpha 0.6)."""
    from PIL import Image, ImageDraw
    rows = _validated_rows(rows)
    width, height = grid_size(len(rows), tile, title)
    draw = ImageDraw.Draw(canvas := Image.new("RGB", (width, height), BACKGROUND))
    font = _font(TEXT_SIZE)
    y = MARGIN
    if title:
        _title(draw, title, width)
        y += TITLE_H
    line_h = font.getbbox("Ag")[3] + 2
    for c, label in enumerate(COLUMNS):
        lines = _wrap(label, font, tile + GAP - 2)
        top = y + HEADER_H - FRAME - 4 - line_h * len(lines)  # bottom-aligned above the tiles
        for k, line in enumerate(lines):
            _text(draw, MARGIN + c * (tile + GAP) + tile / 2, top + k * line_h, line, font, "mt")
    y += HEADER_H
    for r in rows:
        tiles = [_tile(r[k], tile) for k in IMAGE_KEYS] + [_tile(r["pred_template"], tile,
                                                                  r["heat"])]
        for c, t in enumerate(tiles):
            canvas.paste(Image.fromarray(t), (MARGIN + c * (tile + GAP), y))
        x = MARGIN + 2 * (tile + GAP)
        draw.rectangle([x - FRAME, y - FRAME, x + tile + FRAME - 1, y + tile + FRAME - 1],
                       outline=CORRECT_COLOR if r["correct"] else WRONG_COLOR, width=FRAME)
        caption = _fit_text(r["caption"], font, width - 2 * MARGIN)
        _text(draw, MARGIN, y + tile + FRAME + 4, caption, font)
        y += tile + CAPTION_H + ROW_GAP
    # colour scale under the similarity column
    y += 6 - ROW_GAP
    x = MARGIN + 3 * (tile + GAP)
    scale = colormap(np.linspace(-1.0, 1.0, tile))[None].repeat(10, axis=0)
    canvas.paste(Image.fromarray(scale), (x, y))
    for frac, label in ((0.0, "-1"), (0.5, "0"), (1.0, "+1")):
        _text(draw, x + frac * (tile - 1), y + 12, label, font, "mt")
    note = "cosine similarity per cell; darkened: outside the template mask"
    _text(draw, x - GAP, y + 5, _fit_text(note, font, 3 * (tile + GAP) - GAP), font, "rm")
    return _save(canvas, path)


def _save(canvas, path) -> Path:
    (path := Path(path)).parent.mkdir(parents=True, exist_ok=True)
    canvas.save(path, format="PNG")
    return path


def bar_length(value: float, vmax: float = 100.0) -> int:
    """Pixels of a :func:`bar_chart` bar: ``value`` clipped to [0, vmax] on :data:`BAR_AREA_W`."""
    return 0 if not np.isfinite(value) else round(min(max(value, 0.0), vmax) / vmax * BAR_AREA_W)


def bar_chart(values, path, title: str, xlabel: str = "Acc15 (%)", vmax: float = 100.0) -> Path:
    """Save horizontal bars of ``{label: float}`` or, grouped with a legend, ``{label: {series:
    float}}`` -> ``path`` (PNG). A bar is :func:`bar_length` px; its value is printed at its end
    (NaN: no bar, "n/a")."""
    from PIL import Image, ImageDraw
    if not values or not vmax > 0:
        raise ValueError(f"bar_chart needs values and vmax > 0, got {len(values)} and {vmax}")
    nested = [isinstance(v, Mapping) for v in values.values()]
    if any(nested) and not all(nested):
        raise ValueError("bar_chart values must be all numbers or all dicts series -> number")
    groups = {str(k): ({str(s): float(x) for s, x in v.items()} if all(nested) else {"": float(v)})
              for k, v in values.items()}
    series = list(dict.fromkeys(s for g in groups.values() for s in g))
    colours = [BAR_COLORS[k % len(BAR_COLORS)] for k in range(len(series))]
    font = _font(TEXT_SIZE)
    label_w = min(240, max(_width(k, font) for k in groups))
    x0 = MARGIN + label_w + 10
    width = x0 + BAR_AREA_W + VALUE_W + MARGIN
    line_h = font.getbbox("Ag")[3]
    group_h = len(series) * BAR_H + (len(series) - 1) * BAR_SPACING
    plot_h = len(groups) * (group_h + GROUP_GAP) + GROUP_GAP
    legend_h = 24 if all(nested) else 0
    height = MARGIN + TITLE_H + legend_h + plot_h + 6 + line_h + 8 + line_h + MARGIN
    draw = ImageDraw.Draw(canvas := Image.new("RGB", (width, height), BACKGROUND))
    _title(draw, title, width)
    y = MARGIN + TITLE_H
    if legend_h:  # legend: swatch + name per series, centred
        names = [_fit_text(s, font, 160) for s in series]
        x = (width - sum(_width(n, font) + 38 for n in names) + 18) / 2
        for k, name in enumerate(names):
            draw.rectangle([x, y + 4, x + 13, y + 17], fill=colours[k])
            _text(draw, x + 20, y + 11, name, font, "lm")
            x += _width(name, font) + 38
        y += legend_h
    top, bottom = y, y + plot_h
    mag = 10 ** np.floor(np.log10(vmax / 5))  # ticks: 1, 2, 2.5 or 5 x 10^k, at most 6 of them
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= vmax / 5)
    for t in step * np.arange(int(vmax / step + 1e-9) + 1):  # grid lines and tick labels
        x = x0 + bar_length(t, vmax)
        draw.line([x, top, x, bottom], fill=GRID_COLOR)
        draw.line([x, bottom, x, bottom + 5], fill=TEXT_COLOR)
        _text(draw, x, bottom + 6, f"{t:g}", font, "mt")
    draw.line([x0, bottom, x0 + BAR_AREA_W, bottom], fill=TEXT_COLOR)
    draw.line([x0 - 1, top, x0 - 1, bottom], fill=TEXT_COLOR)
    _text(draw, x0 + BAR_AREA_W / 2, bottom + 6 + line_h + 8, xlabel, font, "mt")
    y = top + GROUP_GAP
    for label, g in groups.items():
        _text(draw, x0 - 8, y + group_h / 2, _fit_text(label, font, label_w), font, "rm")
        for k, s in enumerate(series):
            if s not in g:
                continue
            yb, n = y + k * (BAR_H + BAR_SPACING), bar_length(g[s], vmax)
            if n > 0:
                draw.rectangle([x0, yb, x0 + n - 1, yb + BAR_H - 1], fill=colours[k])
            text = "n/a" if np.isnan(g[s]) else f"{g[s]:.1f}"
            _text(draw, x0 + n + 4, yb + BAR_H / 2, text, font, "lm")
        y += group_h + GROUP_GAP
    return _save(canvas, path)
