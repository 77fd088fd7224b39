"""The bank schema as data: fields, dtypes, per-row shapes, units and the versioning rule.

``SCHEMA.md`` beside this file is the human-readable contract; this module is the same contract in
a form the writer, the reader and the validator share, so that the three cannot drift apart.
Change one, change the other, and bump ``SCHEMA_VERSION`` (see "Versioning" in ``SCHEMA.md``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from .exceptions import SchemaVersionError

FORMAT_NAME = "template_bank"
SCHEMA_VERSION = "1.1.0"
KINDS = ("templates", "queries")

# Root attributes whose value is fixed by the contract. They are written so that the file
# explains its own conventions to someone reading it with h5dump, and checked on read.
CONVENTIONS = {
    "camera_convention": "opencv",  # x right, y down, z forward
    "pose_convention": "object_to_camera",  # X_cam = R_m2c @ X_model + t_m2c
    "length_unit": "mm",
    "pixel_center": "integer",  # pixel (u, v) has its centre at (u, v); image spans [-0.5, W-0.5]
    "color_space": "sRGB",
    "channel_order": "RGB",
}

DEFAULT_DEPTH_SCALE_MM = 0.1  # uint16 depth * 0.1 mm: 0.1 mm steps up to 6553.5 mm
DEFAULT_GZIP_LEVEL = 4

# Bits of the per-row ``crop_flags`` of query sets.
CROP_PADDED = 1  # the crop reached outside the source image; the outside was filled with zeros
CROP_TRUNCATED = 2  # the object's full mask extends beyond the crop (the crop cuts the object)


@dataclass(frozen=True)
class Field:
    """One per-row dataset: ``name`` inside the kind's group, with axis 0 = row index."""

    name: str
    dtype: str
    shape: tuple  # per-row shape; "H" and "W" stand for the bank's image height and width
    unit: str
    doc: str
    required: tuple  # kinds for which the field must be present
    optional: tuple = ()  # kinds for which it may be present

    def row_shape(self, height: int, width: int) -> tuple[int, ...]:
        return tuple(height if s == "H" else width if s == "W" else s for s in self.shape)

    @property
    def is_image(self) -> bool:
        return "H" in self.shape


_BOTH = ("templates", "queries")
FIELDS: tuple[Field, ...] = (
    Field("rgb", "uint8", ("H", "W", 3), "sRGB 0-255",
          "colour image, RGB channel order, composited on black", _BOTH),
    Field("mask", "uint8", ("H", "W"), "0/1",
          "full (amodal) object mask: 1 where the object's silhouette is", _BOTH),
    Field("depth", "uint16", ("H", "W"), "depth_scale_mm",
          "z-depth along the optical axis, depth_mm = depth * depth_scale_mm, 0 = no surface; "
          "templates: the object alone (0 outside mask); queries: the scene (SCHEMA.md)",
          ("templates",), ("queries",)),
    Field("R_m2c", "float64", (3, 3), "1", "object-to-camera rotation (OpenCV camera)", _BOTH),
    Field("t_m2c", "float64", (3,), "mm", "object-to-camera translation", _BOTH),
    Field("K", "float64", (3, 3), "px", "intrinsics of the stored image (the crop's)", _BOTH),
    Field("obj_id", "int32", (), "1", "object id, a key of the objects table", _BOTH),
    Field("view_dir", "float64", (3,), "1",
          "unit vector from object origin to camera centre, object frame", _BOTH),
    Field("inplane_deg", "float32", (), "deg",
          "in-plane rotation applied to the base view, counter-clockwise as displayed",
          ("templates",), ("queries",)),
    Field("view_id", "int32", (), "1", "vertex index on the icosphere of `level`", ("templates",)),
    Field("level", "int8", (), "1", "icosphere subdivision level of the view", ("templates",)),
    Field("mask_visib", "uint8", ("H", "W"), "0/1", "visible part of the object mask",
          ("queries",)),
    Field("visib_fract", "float32", (), "1", "visible pixels / mask pixels", ("queries",)),
    Field("scene_id", "int32", (), "1", "scene (BOP scene folder or synthetic scene)",
          ("queries",)),
    Field("im_id", "int32", (), "1", "image id within the scene", ("queries",)),
    Field("inst_id", "int32", (), "1", "index of the object instance in the image's GT list",
          ("queries",)),
    Field("crop_flags", "uint8", (), "bits",
          "bit 0: crop padded outside the source image; bit 1: object cut by the crop",
          ("queries",)),
)
FIELDS_BY_NAME = {f.name: f for f in FIELDS}

# Columns of /objects, one row per object (axis 0 = object index).
OBJECT_COLUMNS = {
    "obj_id": "int32",
    "name": "str",
    "diameter_mm": "float64",
    "symmetry": "str",  # JSON, BOP models_info form: symmetries_continuous / symmetries_discrete
    "mesh_sha256": "str",  # sha256 of the source mesh file; "" when there is no mesh (real data)
    "mesh_units": "str",  # unit of the source mesh file, converted to mm before use
    "row_start": "int64",  # the object's rows are [row_start, row_start + row_count)
    "row_count": "int64",
}

# Per-row keys that must be unique within a bank (and across the shards of a merge).
ROW_KEYS = {
    "templates": ("obj_id", "level", "view_id", "inplane_deg"),
    "queries": ("obj_id", "scene_id", "im_id", "inst_id"),
}

FEATURE_DTYPES = ("float16", "float32")


def fields_for(kind: str, *, include_optional: bool = True) -> list[Field]:
    """Fields that a bank of ``kind`` must (and, with ``include_optional``, may) hold."""
    check_kind(kind)
    return [f for f in FIELDS
            if kind in f.required or (include_optional and kind in f.optional)]


def required_fields(kind: str) -> list[Field]:
    return [f for f in fields_for(kind) if kind in f.required]


def check_kind(kind: str) -> str:
    if kind not in KINDS:
        raise ValueError(f"unknown bank kind {kind!r}; expected one of {', '.join(KINDS)}")
    return kind


def parse_version(text: str) -> tuple[int, int, int]:
    match = re.fullmatch(r"(\d+)\.(\d+)\.(\d+)", str(text).strip())
    if not match:
        raise SchemaVersionError(f"schema_version {text!r} is not a semantic version X.Y.Z")
    return tuple(int(g) for g in match.groups())  # type: ignore[return-value]


def check_version(text: str, path: str = "") -> tuple[int, int, int]:
    """Accept any 1.y.z (a newer minor only adds optional content); refuse other majors."""
    where = f"{path}: " if path else ""
    try:
        version = parse_version(text)
    except SchemaVersionError as err:
        raise SchemaVersionError(f"{where}{err}") from None
    ours = parse_version(SCHEMA_VERSION)
    if version[0] != ours[0]:
        raise SchemaVersionError(
            f"{where}schema version {text} has major {version[0]}, but this template_bank "
            f"reads major {ours[0]} (schema {SCHEMA_VERSION}); install a template_bank release "
            f"for schema {version[0]}.x")
    return version


def newer_minor(text: str) -> bool:
    """True when the file was written under a newer minor version than this library knows."""
    return parse_version(text)[:2] > parse_version(SCHEMA_VERSION)[:2]
