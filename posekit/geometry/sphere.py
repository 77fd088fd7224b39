"""Viewing spheres: icosphere vertices, hemisphere filters, viewpoint presets, nearest view.

Conventions (the project's contract)
------------------------------------
* A *viewing direction* ``view_dir`` is a unit vector (float64, shape (3,)) from the object origin
  to the camera centre, expressed in the object frame; it is a point on the viewing sphere.
  For an object-to-camera pose (R_m2c, t_m2c) it is ``C / |C|`` with ``C = -R_m2c.T @ t_m2c``.
* Poses are object-to-camera, OpenCV camera frame (x right, y down, z forward), translation in mm.
  Templates look at the object origin from ``distance_mm`` (400 mm by default) with world up =
  object +z (see :func:`posekit.geometry.poses.look_at`).
* ``level`` counts midpoint subdivisions of the icosahedron: level L has ``10 * 4**L + 2``
  vertices (0: 12, 1: 42, 2: 162, 3: 642, 4: 2562). The reference code names these spheres one
  lower ("level 2" = 642 vertices, "level 3" = 2562), because Blender's ``subdivisions=1`` is the
  bare icosahedron.
* The base icosahedron has a vertex at the +z pole, an upper ring of 5 at ``z = 1/sqrt(5)`` with
  azimuths 36 + 72 k deg (from +x towards +y), a lower ring at ``z = -1/sqrt(5)`` with azimuths
  72 k deg and the -z pole. This is the orientation of the reference's LINEMOD viewpoint files,
  so our "lm" (301) and 1542 sets equal the reference's (a golden-ratio oriented icosahedron
  would even give 305 upper views at level 3 instead of 301).
* Subdivision keeps existing vertices at their indices and appends each edge midpoint once, in
  face order then edge order, so ``icosphere(L) == icosphere(L + 1)[:len(icosphere(L))]`` bit for
  bit: a vertex index (``view_id``) names the same direction at every level >= its own.
* Template order is view-major, in-plane minor; in-plane angles are ``k * 360 / inplane_steps``
  deg (see :func:`posekit.geometry.poses.apply_inplane` for their sense).

Reference viewpoint files (measured; see ``tests/test_reference_viewpoints.py``)
---------------------------------------------------------------------------------
* ``half_sphere_level2.npy`` (301) and ``half_sphere_level2_and_level3.npy`` (1542 = 301 + 1241)
  equal our "lm" and "lm" + "lm-train" sets, rotations included.
* ``sphere_level2.npy`` (602, T-LESS coarse) is not the 642-sphere without its equator: it is the
  301 upper views plus their mirror images through the xy plane. Our "tless" preset uses that
  construction (hemisphere ``"upper+mirror"``) so that it equals the reference; the true
  icosphere filter ``"no-equator"`` (also 602 views) stays available for custom sets.
  Mirrored views get ``view_id = V + id`` of the upper vertex they mirror (V = vertex count).
* ``sphere_level3.npy`` (2562, T-LESS dense) was sampled from an icosphere turned by 180 deg
  about z relative to the LINEMOD files; our level 4 (and "tless-dense") follows the LINEMOD
  orientation, so it is that set turned by 180 deg about z. The file also uses another
  convention: its translation column holds ``-view_dir`` and its rotations carry an extra
  180 deg in-plane turn. Any such turn only shifts the grid relative to the object: spacing and
  counts are unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np

from .pose_error import angle_deg
from .poses import apply_inplane, look_at

HEMISPHERES = ("upper", "no-equator", "full", "upper+mirror")
# Equator vertices have z == 0.0 exactly (midpoints of +-1/sqrt(5) rings cancel exactly), so any
# tiny threshold separates them; 1e-9 also tolerates directions recomputed from stored poses.
_Z_EPS = 1e-9
_NEAREST_CHUNK = 4096


def _icosahedron() -> tuple[np.ndarray, np.ndarray]:
    """Base icosahedron: vertices (12, 3) float64 unit, faces (20, 3) int64, outward CCW."""
    z_ring = 1.0 / np.sqrt(5.0)
    r_ring = 2.0 / np.sqrt(5.0)
    upper_az = np.deg2rad(72.0 * np.arange(5))
    lower_az = np.deg2rad(36.0 + 72.0 * np.arange(5))
    upper = np.stack([r_ring * np.cos(upper_az), r_ring * np.sin(upper_az),
                      np.full(5, z_ring)], axis=1)
    lower = np.stack([r_ring * np.cos(lower_az), r_ring * np.sin(lower_az),
                      np.full(5, -z_ring)], axis=1)
    vertices = np.concatenate([[[0.0, 0.0, 1.0]], upper, lower, [[0.0, 0.0, -1.0]]])
    # Turn by 180 deg about z (exact: a sign flip) to the reference's orientation: upper ring at
    # 36 + 72 k deg, lower ring at 72 k deg; the connectivity below is unchanged by the turn.
    vertices = vertices * np.array([-1.0, -1.0, 1.0]) + 0.0  # + 0.0 turns -0.0 into 0.0
    faces = []
    for k in range(5):
        u0, u1 = 1 + k, 1 + (k + 1) % 5
        l0, l1 = 6 + k, 6 + (k + 1) % 5
        faces += [(0, u0, u1), (u0, l0, u1), (u1, l0, l1), (11, l1, l0)]
    return vertices, np.asarray(faces, dtype=np.int64)


def _subdivide(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split every triangle into 4 at its edge midpoints; old vertices keep their indices."""
    new_vertices = list(vertices)
    midpoint_of: dict[tuple[int, int], int] = {}

    def midpoint(a: int, b: int) -> int:
        key = (a, b) if a < b else (b, a)
        if key not in midpoint_of:
            m = vertices[a] + vertices[b]
            midpoint_of[key] = len(new_vertices)
            new_vertices.append(m / np.linalg.norm(m))
        return midpoint_of[key]

    new_faces = []
    for a, b, c in faces.tolist():
        ab, bc, ca = midpoint(a, b), midpoint(b, c), midpoint(c, a)
        new_faces += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
    return np.asarray(new_vertices), np.asarray(new_faces, dtype=np.int64)


@cache
def _mesh(level: int) -> tuple[np.ndarray, np.ndarray]:
    if level == 0:
        vertices, faces = _icosahedron()
    else:
        vertices, faces = _subdivide(*_mesh(level - 1))
    vertices.flags.writeable = False
    faces.flags.writeable = False
    return vertices, faces


def _check_level(level: int) -> int:
    if isinstance(level, bool) or not isinstance(level, int | np.integer) or not 0 <= level <= 7:
        raise ValueError(f"icosphere level must be an int in [0, 7], got {level!r}")
    return int(level)


def icosphere(level: int) -> np.ndarray:
    """Unit vertices of the icosphere after ``level`` midpoint subdivisions.

    Parameters
    ----------
    level : int
        Number of subdivisions, 0 (icosahedron) to 7.

    Returns
    -------
    np.ndarray
        (10 * 4**level + 2, 3) float64 unit vectors, read-only (cached; copy to modify).
        Row i is the direction of ``view_id`` i.
    """
    return _mesh(_check_level(level))[0]


def icosphere_faces(level: int) -> np.ndarray:
    """Triangles of :func:`icosphere` as (20 * 4**level, 3) int64 vertex indices, read-only."""
    return _mesh(_check_level(level))[1]


def _check_hemisphere(hemisphere: str) -> str:
    if hemisphere not in HEMISPHERES:
        raise ValueError(f"unknown hemisphere {hemisphere!r}; expected one of "
                         f"{', '.join(map(repr, HEMISPHERES))}")
    return hemisphere


def select_views(level: int, hemisphere: str) -> np.ndarray:
    """View ids of ``icosphere(level)`` kept by a hemisphere filter, ascending.

    Parameters
    ----------
    level : int
        Icosphere subdivision level.
    hemisphere : {"upper", "no-equator", "full", "upper+mirror"}
        "upper": z > 1e-9 (camera above the object's xy plane); "no-equator": |z| > 1e-9;
        "full": every vertex; "upper+mirror": the upper views followed by their mirror images
        through the xy plane (the reference's T-LESS coarse set), numbered ``V + upper id``.

    Returns
    -------
    np.ndarray
        (V',) int32 view ids; resolve them to directions with :func:`view_directions`.
    """
    z = icosphere(level)[:, 2]
    if _check_hemisphere(hemisphere) == "upper+mirror":
        upper = np.flatnonzero(z > _Z_EPS)
        return np.concatenate([upper, len(z) + upper]).astype(np.int32)
    keep = {"upper": z > _Z_EPS, "no-equator": np.abs(z) > _Z_EPS,
            "full": np.ones(z.shape, bool)}[_check_hemisphere(hemisphere)]
    return np.flatnonzero(keep).astype(np.int32)


def view_directions(level: int, view_ids: np.ndarray) -> np.ndarray:
    """(N, 3) float64 unit directions of view ids of ``level`` (mirrored ids included)."""
    vertices = icosphere(level)
    ids = np.asarray(view_ids, dtype=np.int64)
    if ids.size and (ids.min() < 0 or ids.max() >= 2 * len(vertices)):
        raise ValueError(f"view ids must lie in [0, {2 * len(vertices)}) at level {level}")
    mirrored = ids >= len(vertices)
    dirs = vertices[np.where(mirrored, ids - len(vertices), ids)]
    dirs[mirrored, 2] *= -1.0
    return dirs


def nearest_view(bank_dirs: np.ndarray, query_dirs: np.ndarray,
                 chunk: int = _NEAREST_CHUNK) -> tuple[np.ndarray, np.ndarray]:
    """Nearest bank direction to each query direction (largest cosine).

    Parameters
    ----------
    bank_dirs : np.ndarray
        (N, 3) viewing directions (normalised here).
    query_dirs : np.ndarray
        (M, 3) or (3,) viewing directions (normalised here).
    chunk : int
        Queries per matrix product, bounding memory to about ``chunk * N`` floats.

    Returns
    -------
    idx : np.ndarray
        (M,) int64 row of ``bank_dirs`` nearest to each query (first one on ties).
    angle_deg : np.ndarray
        (M,) float64 angle to it in degrees.
    """
    bank = _unit(np.asarray(bank_dirs, dtype=np.float64).reshape(-1, 3))
    queries = _unit(np.asarray(query_dirs, dtype=np.float64).reshape(-1, 3))
    idx = np.empty(len(queries), dtype=np.int64)
    for start in range(0, len(queries), chunk):
        cos = queries[start:start + chunk] @ bank.T
        idx[start:start + chunk] = np.argmax(cos, axis=1)
    return idx, angle_deg(queries, bank[idx])


def nearest_neighbour_spacing_deg(dirs: np.ndarray) -> np.ndarray:
    """Angle from each direction to its nearest other direction.

    Parameters
    ----------
    dirs : np.ndarray
        (N, 3) unit directions, N >= 2, assumed distinct.

    Returns
    -------
    np.ndarray
        (N,) float64 degrees.
    """
    dirs = _unit(np.asarray(dirs, dtype=np.float64))
    cos = dirs @ dirs.T  # picks the nearest; its angle comes from angle_deg, not arccos
    np.fill_diagonal(cos, -np.inf)
    return angle_deg(dirs, dirs[np.argmax(cos, axis=1)])


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


@dataclass(frozen=True)
class TemplateViews:
    """Every template of a viewpoint set, view-major then in-plane minor (N rows).

    Attributes
    ----------
    level : np.ndarray
        (N,) int8 icosphere level that ``view_id`` indexes (one value per row so that sets mixing
        levels, such as :func:`reference_lm_1542_views`, keep unique (level, view_id, inplane)).
    view_id : np.ndarray
        (N,) int32 vertex index into ``icosphere(level)``.
    view_dir : np.ndarray
        (N, 3) float64 unit object-to-camera direction, object frame.
    inplane_deg : np.ndarray
        (N,) float64 in-plane rotation in degrees, ``k * 360 / inplane_steps``.
    R_m2c : np.ndarray
        (N, 3, 3) float64 object-to-camera rotation (OpenCV camera).
    t_m2c : np.ndarray
        (N, 3) float64 object-to-camera translation in mm, ``(0, 0, distance_mm)``.
    """

    level: np.ndarray
    view_id: np.ndarray
    view_dir: np.ndarray
    inplane_deg: np.ndarray
    R_m2c: np.ndarray
    t_m2c: np.ndarray

    def __len__(self) -> int:
        return len(self.view_id)


@dataclass(frozen=True)
class ViewpointSpec:
    """A template viewpoint set: sphere level, hemisphere filter, in-plane steps, distance.

    Attributes
    ----------
    level : int
        Icosphere subdivision level (see :func:`icosphere`).
    hemisphere : {"upper", "no-equator", "full"}
        Filter of :func:`select_views`.
    inplane_steps : int
        Number of in-plane rotations per view, ``k * 360 / inplane_steps`` deg, k = 0..steps-1.
    distance_mm : float
        Camera-to-object-origin distance in mm.
    """

    level: int
    hemisphere: str
    inplane_steps: int = 1
    distance_mm: float = 400.0

    def __post_init__(self) -> None:
        _check_level(self.level)
        _check_hemisphere(self.hemisphere)
        steps = self.inplane_steps
        if isinstance(steps, bool) or not isinstance(steps, int | np.integer) or steps < 1:
            raise ValueError(f"inplane_steps must be an int >= 1, got {steps!r}")
        if not isinstance(self.distance_mm, int | float | np.number) \
                or not np.isfinite(self.distance_mm) or self.distance_mm <= 0:
            raise ValueError(f"distance_mm must be finite and > 0, got {self.distance_mm!r}")

    def __len__(self) -> int:
        return len(select_views(self.level, self.hemisphere)) * self.inplane_steps

    def views(self) -> TemplateViews:
        """All templates of this set as a :class:`TemplateViews` (N = views x inplane_steps)."""
        ids = select_views(self.level, self.hemisphere)
        return _build_views(np.full(len(ids), self.level, np.int8), ids, self.inplane_steps,
                            float(self.distance_mm))


def _build_views(levels: np.ndarray, ids: np.ndarray, inplane_steps: int,
                 distance_mm: float) -> TemplateViews:
    dirs = np.empty((len(ids), 3))
    for level in np.unique(levels).tolist():
        dirs[levels == level] = view_directions(level, ids[levels == level])
    R_base, t_base = look_at(dirs, distance_mm)
    inplane = np.arange(inplane_steps) * (360.0 / inplane_steps)
    R, t = apply_inplane(R_base[:, None], t_base[:, None], inplane[None, :])
    n = len(ids) * inplane_steps
    return TemplateViews(
        level=np.repeat(levels, inplane_steps).astype(np.int8),
        view_id=np.repeat(ids, inplane_steps).astype(np.int32),
        view_dir=np.repeat(dirs, inplane_steps, axis=0),
        inplane_deg=np.tile(inplane, len(ids)),
        R_m2c=R.reshape(n, 3, 3),
        t_m2c=t.reshape(n, 3),
    )


PRESETS: dict[str, ViewpointSpec] = {
    "lm": ViewpointSpec(3, "upper", 1),
    "lm-train": ViewpointSpec(4, "upper", 1),
    "tless": ViewpointSpec(3, "upper+mirror", 36),  # equals the reference's 602 set
    "tless-dense": ViewpointSpec(4, "full", 36),
}


def get_preset(name: str) -> ViewpointSpec:
    """The :class:`ViewpointSpec` of a preset name ("lm", "lm-train", "tless", "tless-dense")."""
    try:
        return PRESETS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown viewpoint preset {name!r}; expected one of "
                         f"{', '.join(map(repr, PRESETS))}") from None


def reference_lm_1542_views(distance_mm: float = 400.0) -> TemplateViews:
    """The reference's 1542 LINEMOD training templates: "lm" (301) followed by "lm-train" (1241).

    As a set of directions it holds only 1241, since the level-3 upper views are also level-4
    vertices (same index, same coordinates); rows keep distinct (level, view_id) keys.

    Returns
    -------
    TemplateViews
        1542 rows; ``level`` is 3 for the first 301 and 4 for the rest.
    """
    lm, train = select_views(3, "upper"), select_views(4, "upper")
    levels = np.concatenate([np.full(len(lm), 3, np.int8), np.full(len(train), 4, np.int8)])
    return _build_views(levels, np.concatenate([lm, train]), 1, float(distance_mm))
