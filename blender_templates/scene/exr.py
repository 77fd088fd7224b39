"""Minimal OpenEXR reader in numpy: the render output of Blender 3.4 and 5.0 read back exactly.

Reading the 'Render Result' image does not work in background mode, so every render is written
to a (multilayer) EXR on a RAM disk and parsed here. Supported: scanline images (not tiled, not
deep), single-part (Blender <= 4.x, and 5.x "interleaved") and multi-part (Blender 5.x
multilayer) files, compression NONE, ZIPS and ZIP, pixel types HALF and FLOAT. This is the
subset Blender writes with ``exr_codec`` NONE / ZIP / ZIPS; anything else raises ``ValueError``.

Format reference: "OpenEXR File Layout" (openexr.com, file layout and multi-part documents).
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

from ..errors import RenderError

_MAGIC = 20000630
_TILED, _NON_IMAGE, _MULTIPART = 0x200, 0x800, 0x1000
_COMPRESSION = {0: "NONE", 1: "RLE", 2: "ZIPS", 3: "ZIP", 4: "PIZ", 5: "PXR24", 6: "B44",
                7: "B44A", 8: "DWAA", 9: "DWAB"}
_LINES_PER_BLOCK = {"NONE": 1, "ZIPS": 1, "ZIP": 16}
_PIXEL_DTYPE = {1: np.dtype("<f2"), 2: np.dtype("<f4")}  # 0 = UINT is not used by Blender


def _cstring(buf: bytes, pos: int) -> tuple[str, int]:
    end = buf.index(b"\0", pos)
    return buf[pos:end].decode("latin-1"), end + 1


def _channels(value: bytes) -> list[tuple[str, int]]:
    out, pos = [], 0
    while value[pos] != 0:
        name, pos = _cstring(value, pos)
        pixel_type, _linear, xs, ys = struct.unpack_from("<iB3xii", value, pos)
        pos += 16
        if (xs, ys) != (1, 1):
            raise ValueError(f"EXR channel {name}: subsampled channels are not supported")
        out.append((name, pixel_type))
    return out


def _read_header(buf: bytes, pos: int) -> tuple[dict, int]:
    header = {}
    while buf[pos] != 0:
        name, pos = _cstring(buf, pos)
        kind, pos = _cstring(buf, pos)
        (size,) = struct.unpack_from("<i", buf, pos)
        value = buf[pos + 4:pos + 4 + size]
        pos += 4 + size
        if kind == "chlist":
            header[name] = _channels(value)
        elif kind == "box2i":
            header[name] = struct.unpack("<4i", value)
        elif kind == "compression":
            header[name] = _COMPRESSION.get(value[0], str(value[0]))
        elif kind == "int":
            header[name] = struct.unpack("<i", value)[0]
        elif kind == "string":
            header[name] = value.decode("utf-8", "replace")
        else:
            header[name] = value
    return header, pos + 1


def _unzip(data: bytes, expected: int) -> bytes:
    """Undo EXR ZIP/ZIPS: zlib, then the byte predictor, then the two-halves interleave."""
    raw = np.frombuffer(zlib.decompress(data), np.uint8)
    if raw.size != expected:
        raise ValueError(f"EXR ZIP block has {raw.size} bytes, expected {expected}")
    delta = raw.astype(np.int64)
    delta[1:] -= 128  # predictor: t[i] = t[i-1] + d[i] - 128 (mod 256)
    t = (np.cumsum(delta) % 256).astype(np.uint8)
    half = (expected + 1) // 2
    out = np.empty(expected, np.uint8)
    out[0::2] = t[:half]
    out[1::2] = t[half:]
    return out.tobytes()


def _decode_part(buf: bytes, header: dict, offsets: np.ndarray, part: int | None) -> dict:
    x0, y0, x1, y1 = header["dataWindow"]
    width, height = x1 - x0 + 1, y1 - y0 + 1
    codec = header.get("compression", "NONE")
    if codec not in _LINES_PER_BLOCK:
        raise ValueError(f"EXR compression {codec} is not supported (use NONE, ZIP or ZIPS)")
    channels = header["channels"]
    for name, pixel_type in channels:
        if pixel_type not in _PIXEL_DTYPE:
            raise ValueError(f"EXR channel {name}: pixel type {pixel_type} is not supported")
    dtypes = [_PIXEL_DTYPE[t] for _, t in channels]
    row_bytes = sum(d.itemsize for d in dtypes) * width
    planes = {name: np.empty((height, width), np.float32) for name, _ in channels}
    lines = _LINES_PER_BLOCK[codec]
    for offset in offsets.tolist():
        pos = int(offset)
        if part is not None:
            pos += 4  # part number
        y, size = struct.unpack_from("<ii", buf, pos)
        data = buf[pos + 8:pos + 8 + size]
        n_lines = min(lines, y1 - y + 1)
        if codec != "NONE" and size < row_bytes * n_lines:
            data = _unzip(data, row_bytes * n_lines)
        col = 0
        block = np.frombuffer(data, np.uint8).reshape(n_lines, row_bytes)
        for (name, _), dtype in zip(channels, dtypes, strict=True):
            nbytes = dtype.itemsize * width
            values = block[:, col:col + nbytes].copy().view(dtype)
            planes[name][y - y0:y - y0 + n_lines] = values
            col += nbytes
    return planes


def read_exr(path: str) -> dict[str, np.ndarray]:
    """All channels of an EXR file.

    Parameters
    ----------
    path : str
        EXR file written by Blender (single- or multi-part scanline).

    Returns
    -------
    dict
        Channel name (e.g. ``"ViewLayer.Combined.R"``, ``"ViewLayer.Depth.Z"``; plain ``"R"`` in
        single-layer files) -> (H, W) float32 array, row 0 = top of the image. Multi-part files
        name channels as stored; Blender 5 already prefixes them with layer and pass.
    """
    with open(path, "rb") as handle:
        buf = handle.read()
    magic, version = struct.unpack_from("<ii", buf, 0)
    if magic != _MAGIC:
        raise ValueError(f"{path}: not an OpenEXR file")
    if version & (_TILED | _NON_IMAGE):
        raise ValueError(f"{path}: tiled or deep EXR files are not supported")
    pos, headers = 8, []
    if version & _MULTIPART:
        while buf[pos] != 0:
            header, pos = _read_header(buf, pos)
            headers.append(header)
        pos += 1
    else:
        header, pos = _read_header(buf, pos)
        headers.append(header)
    channels: dict[str, np.ndarray] = {}
    for index, header in enumerate(headers):
        x0, y0, x1, y1 = header["dataWindow"]
        lines = _LINES_PER_BLOCK.get(header.get("compression", "NONE"), 1)
        count = header.get("chunkCount", -(-(y1 - y0 + 1) // lines))
        offsets = np.frombuffer(buf, "<u8", count, pos)
        pos += 8 * count
        part = index if version & _MULTIPART else None
        channels.update(_decode_part(buf, header, offsets, part))
    return channels


def channel(channels: dict, pass_name: str, component: str) -> np.ndarray:
    """One channel of a render by pass and component; Blender names them differently by
    version and file layout (``ViewLayer.Depth.Z``, ``Depth.Z``, ``Z``)."""
    for key in (f"ViewLayer.{pass_name}.{component}", f"{pass_name}.{component}", component):
        if key in channels:
            return channels[key]
    raise RenderError(f"render output has no {pass_name}.{component} channel "
                      f"(channels: {sorted(channels)})")


def rgba_depth(channels: dict) -> tuple[np.ndarray, np.ndarray]:
    """(linear premultiplied RGBA (H, W, 4), z-depth in m (H, W)) of a render's channels."""
    rgba = np.stack([channel(channels, "Combined", c) for c in "RGBA"], axis=-1)
    return rgba, channel(channels, "Depth", "Z")
