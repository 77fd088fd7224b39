"""Validator of the bank contract (``SCHEMA.md``); ``python -m template_bank validate FILE``.

``validate_bank`` returns a list of problems, each naming the dataset and the row; an empty list
means the file is valid. Row checks run in blocks so that validating a large bank stays within a
bounded amount of memory.
"""

from __future__ import annotations

import json
import os

import h5py
import numpy as np

from posekit.geometry.sphere import icosphere, view_directions

from . import schema
from .exceptions import BankError, ValidationError
from .h5util import first_duplicate, read_str_column, row_chunks
from .header import read_header
from .objects import OBJECT_COLUMNS_REQUIRED, symmetry_problem

BLOCK = 256  # rows per block for image checks
ROT_ATOL = 1e-5
VIEW_DIR_ATOL = 1e-4


class _Problems(list):
    def __init__(self, limit: int):
        super().__init__()
        self.limit = limit

    def add(self, message: str) -> None:
        if len(self) < self.limit:
            self.append(message)

    @property
    def full(self) -> bool:
        return len(self) >= self.limit


def validate_bank(path: str | os.PathLike, *, allow_incomplete: bool = False,
                  max_problems: int = 50) -> list[str]:
    """All problems found in ``path`` (empty when valid). Never raises for a bad file; raises
    ValueError for ``max_problems`` < 1, which would stop before the first check and call any
    file valid."""
    if max_problems < 1:
        raise ValueError(f"max_problems must be at least 1, got {max_problems}")
    problems = _Problems(max_problems)
    try:
        from .h5util import open_h5

        with open_h5(path) as h5:
            _validate_open(h5, str(path), problems, allow_incomplete)
    except BankError as err:
        problems.add(str(err))
    except (OSError, KeyError, ValueError, TypeError) as err:
        problems.add(f"{path}: unreadable content ({type(err).__name__}: {err})")
    return list(problems)


def check_bank(path: str | os.PathLike, **kwargs) -> None:
    """Raise ``ValidationError`` listing every problem unless ``path`` is a valid bank."""
    problems = validate_bank(path, **kwargs)
    if problems:
        raise ValidationError(str(path), problems)


def _validate_open(h5: h5py.File, path: str, problems: _Problems, allow_incomplete: bool) -> None:
    header = read_header(h5, path)
    if not header.complete and not allow_incomplete:
        problems.add(f"{path}: root attribute 'complete' is "
                     f"{'false' if 'complete' in h5.attrs else 'missing'}: the writer did not "
                     f"finish")
    for key, value in schema.CONVENTIONS.items():
        got = h5.attrs.get(key)
        got = got.decode() if isinstance(got, bytes) else got
        if got != value:
            problems.add(f"{path}: root attribute {key!r} is {got!r}, the contract says {value!r}")
    for name in ("meta/config", "meta/versions"):
        if name not in h5:
            problems.add(f"{path}: dataset /{name} is missing")
        else:
            try:
                json.loads(h5[name][()])
            except (ValueError, TypeError):
                problems.add(f"{path}: /{name} is not valid JSON")
    n = _check_fields(h5, path, header, problems)
    if n is None:
        return
    objects = _check_objects(h5, path, n, problems)
    _check_row_keys(h5[header.kind], path, header.kind, problems)
    if objects is not None and not problems.full:
        _check_rows(h5, path, header, objects, problems)
    if "features" in h5 and not problems.full:
        from .features import check_features_group

        for message in check_features_group(h5["features"], path, n):
            problems.add(message)


def _check_fields(h5: h5py.File, path: str, header, problems: _Problems) -> int | None:
    group = h5[header.kind]
    h, w = header.image_size
    n = header.num_rows
    if n < 0:
        problems.add(f"{path}: /{header.kind} has no 'rows_committed' attribute")
        return None
    if n == 0:  # BankWriter refuses to finish one; a file like this was made by other means
        problems.add(f"{path}: /{header.kind} has no rows (an empty bank)")
    known = {f.name: f for f in schema.fields_for(header.kind)}
    for f in schema.required_fields(header.kind):
        if f.name not in group:
            problems.add(f"{path}: required dataset /{header.kind}/{f.name} is missing")
    ok = True
    for name in group:
        ds, where = group[name], f"{path}: /{header.kind}/{name}"
        if name not in known:
            if not schema.newer_minor(header.schema_version):
                problems.add(f"{where}: not part of schema {schema.SCHEMA_VERSION}")
            continue
        f = known[name]
        shape = (n, *f.row_shape(h, w))
        if ds.dtype != np.dtype(f.dtype):
            problems.add(f"{where}: dtype {ds.dtype}, the contract says {f.dtype}")
            ok = False
        if ds.shape != shape:
            problems.add(f"{where}: shape {ds.shape}, expected {shape} ({n} committed rows)")
            ok = False
        if name == "depth" and not float(ds.attrs.get("depth_scale_mm", 0)) > 0:
            problems.add(f"{where}: attribute depth_scale_mm missing or not positive")
            ok = False
    missing = any(f.name not in group for f in schema.required_fields(header.kind))
    return n if ok and not missing else None


def _check_objects(h5: h5py.File, path: str, n: int, problems: _Problems):
    group = h5.get("objects")
    if group is None:
        problems.add(f"{path}: group /objects is missing")
        return None
    for column in OBJECT_COLUMNS_REQUIRED:
        if column not in group:
            problems.add(f"{path}: dataset /objects/{column} is missing")
            return None
    ids = group["obj_id"][()]
    starts, counts = group["row_start"][()], group["row_count"][()]
    diam = group["diameter_mm"][()]
    if not len(ids) == len(starts) == len(counts) == len(diam):
        problems.add(f"{path}: /objects columns have different lengths")
        return None
    if len(set(ids.tolist())) != len(ids):
        problems.add(f"{path}: /objects/obj_id has duplicates: {ids.tolist()}")
    expected_start = 0
    for i, obj_id in enumerate(ids.tolist()):
        if starts[i] != expected_start or counts[i] <= 0:
            problems.add(f"{path}: /objects row {i} (obj {obj_id}): rows [{starts[i]}, "
                         f"{starts[i] + counts[i]}) do not continue the previous object's range "
                         f"at {expected_start} (ranges must tile the rows in order)")
        expected_start = starts[i] + counts[i]
        if not (np.isfinite(diam[i]) and 1.0 <= diam[i] <= 1e5):
            problems.add(f"{path}: /objects/diameter_mm[{i}] (obj {obj_id}) = {diam[i]} is not a "
                         f"plausible size in mm")
    if expected_start != n:
        problems.add(f"{path}: /objects row ranges cover {expected_start} rows, the bank has {n}")
    for i, text in enumerate(read_str_column(group["symmetry"])):
        try:
            problem = symmetry_problem(json.loads(text))
        except ValueError:
            problem = "not valid JSON"
        if problem:
            problems.add(f"{path}: /objects/symmetry[{i}] (obj {ids[i]}): {problem}")
    return {"ids": ids, "starts": starts, "counts": counts, "diameter": diam}


def _check_row_keys(group: h5py.Group, path: str, kind: str, problems: _Problems) -> None:
    """SCHEMA.md: row keys are unique (a duplicate counts a view twice in every metric)."""
    names = schema.ROW_KEYS[kind]
    if problems.full or any(name not in group for name in names):
        return  # a missing key column is reported by _check_fields
    keys = np.stack([group[name][()].astype(np.float64) for name in names], axis=1)
    if (pair := first_duplicate(keys)) is not None:
        a, b = pair
        key = ", ".join(f"{n}={v:g}" for n, v in zip(names, keys[a].tolist(), strict=True))
        problems.add(f"{path}: /{kind} rows {a} and {b} have the same row key ({key}); row "
                     f"keys are unique (SCHEMA.md)")


def _check_rows(h5: h5py.File, path: str, header, objects: dict, problems: _Problems) -> None:
    group, kind = h5[header.kind], header.kind
    n = header.num_rows
    per_row_obj = np.repeat(objects["ids"], objects["counts"]) if len(objects["ids"]) else []
    diameter_of = dict(zip(objects["ids"].tolist(), objects["diameter"].tolist(), strict=True))
    for block in row_chunks(n, BLOCK):
        if problems.full:
            return
        cols = {name: group[name][block] for name in group if name in schema.FIELDS_BY_NAME}
        rows = np.arange(block.start, block.stop)
        if len(per_row_obj) == n and not np.array_equal(cols["obj_id"], per_row_obj[block]):
            bad = rows[cols["obj_id"] != per_row_obj[block]][0]
            problems.add(f"{path}: /{kind}/obj_id[{bad}] disagrees with the /objects row ranges")
        for name, values in cols.items():
            if values.dtype.kind == "f" and not np.isfinite(values).all():
                bad = rows[~np.isfinite(values.reshape(len(rows), -1)).all(axis=1)][0]
                problems.add(f"{path}: /{kind}/{name}[{bad}] contains NaN or inf")
                return
        diameters = np.array([diameter_of.get(i, np.nan) for i in cols["obj_id"].tolist()])
        if "depth" in cols:
            cols["depth_mm"] = cols["depth"] * float(group["depth"].attrs["depth_scale_mm"])
        cols["diameters"] = diameters
        for message in _row_problems(cols, rows, diameters, header):
            problems.add(f"{path}: /{kind}/{message}")


def _first(rows: np.ndarray, bad: np.ndarray) -> int:
    return int(rows[np.nonzero(bad)[0][0]])


def _row_problems(cols: dict, rows: np.ndarray, diameters: np.ndarray, header):
    """Per-row contract checks on one block; yields 'dataset[row]: problem' messages."""
    yield from pose_problems(cols, rows, diameters, header.kind, header.image_size)
    if "inplane_deg" in cols:
        angle = cols["inplane_deg"]
        if (bad := (angle < 0) | (angle >= 360)).any():
            yield f"inplane_deg[{_first(rows, bad)}]: outside [0, 360)"
    if "level" in cols:
        yield from _check_sphere_ids(cols, rows)
    yield from _check_images(cols, rows, header)
    if header.kind == "queries":
        yield from _check_queries(cols, rows)


POSE_COLUMNS = ("R_m2c", "t_m2c", "K", "view_dir")


def pose_problems(cols: dict, rows: np.ndarray, diameters: np.ndarray, kind: str,
                  image_size: tuple[int, int]):
    """The checks of the pose columns alone (``POSE_COLUMNS``): what ``matcher.eval`` runs on
    every bank it reads, without the images, so that eval and validate accept the same poses."""
    for name in POSE_COLUMNS:
        values = np.asarray(cols[name], np.float64)
        if (bad := ~np.isfinite(values.reshape(len(rows), -1)).all(axis=1)).any():
            yield f"{name}[{_first(rows, bad)}]: contains NaN or inf"
            return
    R, t, K = cols["R_m2c"], cols["t_m2c"], cols["K"]
    h, w = image_size
    ortho = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2), initial=0.0)
    det = np.linalg.det(R) if len(R) else np.ones(0)
    if (bad := (ortho > ROT_ATOL) | (np.abs(det - 1) > ROT_ATOL)).any():
        i = np.nonzero(bad)[0][0]
        yield (f"R_m2c[{rows[i]}]: not a rotation (max |R R^T - I| = {ortho[i]:.2e}, "
               f"det = {det[i]:+.4f})")
    dist = np.linalg.norm(t, axis=1)
    if (bad := ~(dist > 0.5 * diameters)).any():
        i = np.nonzero(bad)[0][0]
        yield (f"t_m2c[{rows[i]}]: camera at {dist[i]:.4g} from the object origin, inside an "
               f"object of diameter {diameters[i]:.4g} mm: are the translations in metres "
               f"where millimetres are declared?")
    if (bad := t[:, 2] <= 0).any():
        yield f"t_m2c[{_first(rows, bad)}]: object behind the camera (z <= 0)"
    yield from _check_K(K, rows, h, w, centre_inside=kind == "templates")
    expected = -np.einsum("nji,nj->ni", R, t) / np.maximum(dist, 1e-12)[:, None]
    if (bad := np.abs(cols["view_dir"] - expected).max(axis=1, initial=0.0)
            > VIEW_DIR_ATOL).any():
        yield (f"view_dir[{_first(rows, bad)}]: differs from the direction -R^T t / |t| given "
               f"by the pose")


def _check_sphere_ids(cols: dict, rows: np.ndarray):
    """Templates on an icosphere (level >= 0) must have the direction of their view id."""
    level, view_id = cols["level"].astype(int), cols["view_id"].astype(int)
    if (bad := (level < -1) | (level > 7)).any():
        yield f"level[{_first(rows, bad)}]: must be -1 (not on an icosphere) or in [0, 7]"
        return
    for lv in np.unique(level[level >= 0]).tolist():
        sel = np.nonzero(level == lv)[0]
        limit = 2 * len(icosphere(lv))
        if (bad := (view_id[sel] < 0) | (view_id[sel] >= limit)).any():
            yield f"view_id[{rows[sel][bad][0]}]: outside [0, {limit}) for level {lv}"
            return
        expected = view_directions(lv, view_id[sel])
        if (bad := np.abs(cols["view_dir"][sel] - expected).max(axis=1) > VIEW_DIR_ATOL).any():
            yield (f"view_dir[{rows[sel][bad][0]}]: not the direction of view_id "
                   f"{view_id[sel][bad][0]} at level {lv}")
            return


def _check_K(K: np.ndarray, rows: np.ndarray, h: int, w: int, centre_inside: bool):
    """Pinhole K. Templates keep the principal point in the image; a query's bounding-box crop
    of an off-centre object legitimately moves it outside, so queries only get a loose bound."""
    bottom_ok = np.all(np.abs(K[:, 2] - [0, 0, 1]) < 1e-9, axis=1) & (np.abs(K[:, 1, 0]) < 1e-9)
    focal_ok = (K[:, 0, 0] > 0) & (K[:, 1, 1] > 0) & (np.abs(K[:, 0, 1]) < 1e-6 * K[:, 0, 0])
    margin = 0.0 if centre_inside else 100.0  # how many image sizes beyond the image
    cx, cy = K[:, 0, 2], K[:, 1, 2]
    centre_ok = ((cx >= -0.5 - margin * w) & (cx <= w - 0.5 + margin * w)
                 & (cy >= -0.5 - margin * h) & (cy <= h - 0.5 + margin * h))
    if (bad := ~(bottom_ok & focal_ok & centre_ok)).any():
        i = np.nonzero(bad)[0][0]
        where = "inside the image" if centre_inside else "within 100 image sizes"
        yield (f"K[{rows[i]}]: not a pinhole intrinsic matrix of a {w}x{h} image "
               f"(need [[fx,0,cx],[0,fy,cy],[0,0,1]], fx, fy > 0, principal point {where}): "
               f"{np.round(K[i], 4).tolist()}")


def _check_images(cols: dict, rows: np.ndarray, header):
    mask = cols["mask"]
    if (bad := (mask > 1).reshape(len(rows), -1).any(axis=1)).any():
        yield f"mask[{_first(rows, bad)}]: values other than 0 and 1"
        return
    area = mask.reshape(len(rows), -1).sum(axis=1)
    if header.kind == "templates" and (bad := area == 0).any():
        yield f"mask[{_first(rows, bad)}]: empty mask (the object is not in the template)"
    if "depth" in cols:  # templates: the object alone; queries: the scene (SCHEMA.md)
        depth = cols["depth"]
        if header.kind == "templates" and (bad := ((depth > 0) & (mask == 0)).reshape(
                len(rows), -1).any(axis=1)).any():
            yield f"depth[{_first(rows, bad)}]: non-zero depth outside the mask"
        if header.kind == "templates" and (bad := ((depth == 0) & (mask == 1)).reshape(
                len(rows), -1).any(axis=1)).any():
            yield f"depth[{_first(rows, bad)}]: zero depth inside the mask"
        yield from _check_depth_units(cols, rows, cols.get("mask_visib", mask))
    # Geometric smoke test: the projected object origin lies inside the mask's bounding box
    # (the box, not the mask, so that objects with holes at their centre still pass).
    uv = np.einsum("nij,nj->ni", cols["K"], cols["t_m2c"])
    uv = uv[:, :2] / uv[:, 2:3]
    for i in np.nonzero(area > 0)[0]:
        ys, xs = np.nonzero(mask[i])
        margin = 2.0
        if not (xs.min() - margin <= uv[i, 0] <= xs.max() + margin
                and ys.min() - margin <= uv[i, 1] <= ys.max() + margin):
            yield (f"mask[{rows[i]}]: the object origin projects to ({uv[i, 0]:.1f}, "
                   f"{uv[i, 1]:.1f}), outside the mask's bounding box [{xs.min()}, {xs.max()}] x "
                   f"[{ys.min()}, {ys.max()}]: pose, K and image disagree")
            return


def _check_depth_units(cols: dict, rows: np.ndarray, seen: np.ndarray):
    """The object's depth (where ``seen``: the mask, or a query's visible mask, since a query's
    depth is the scene's) lies within one diameter of the origin's (catches metres vs mm)."""
    diameters = cols["diameters"]
    for i in range(len(rows)):
        inside = cols["depth_mm"][i][(cols["depth"][i] > 0) & (seen[i] > 0)]
        if inside.size and abs(np.median(inside) - cols["t_m2c"][i, 2]) > diameters[i]:
            yield (f"depth[{rows[i]}]: median depth {np.median(inside):.4g} mm inside the mask is "
                   f"far from the object's depth t_m2c z = {cols['t_m2c'][i, 2]:.4g} mm: wrong "
                   f"depth_scale_mm or units")
            return


def _check_queries(cols: dict, rows: np.ndarray):
    mask, visib = cols["mask"], cols["mask_visib"]
    n = len(rows)
    if (bad := (visib > 1).reshape(n, -1).any(axis=1)).any():
        yield f"mask_visib[{_first(rows, bad)}]: values other than 0 and 1"
        return
    if (bad := ((visib == 1) & (mask == 0)).reshape(n, -1).any(axis=1)).any():
        yield f"mask_visib[{_first(rows, bad)}]: visible pixels outside the full mask"
    fract = cols["visib_fract"]
    if (bad := (fract < 0) | (fract > 1)).any():
        yield f"visib_fract[{_first(rows, bad)}]: outside [0, 1]"
    # The stored fraction is measured on the source image, so it can only be checked where the
    # crop kept the whole object and stayed inside the image.
    area = mask.reshape(n, -1).sum(axis=1)
    measured = visib.reshape(n, -1).sum(axis=1) / np.maximum(area, 1)
    inside = (cols["crop_flags"] & (schema.CROP_PADDED | schema.CROP_TRUNCATED)) == 0
    if (bad := inside & (area > 0) & (np.abs(measured - fract) > 0.1)).any():
        i = np.nonzero(bad)[0][0]
        yield (f"visib_fract[{rows[i]}]: {fract[i]:.3f} but mask_visib / mask = "
               f"{measured[i]:.3f}")
