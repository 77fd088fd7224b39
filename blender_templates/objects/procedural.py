"""Procedural training objects: seeded textured shapes generated in numpy (geometry) and turned
into Blender meshes with per-vertex colours (``--models training:...``, ``builtin:proc:...``).

A shape is named ``proc:<kind>:<seed>``; the same name gives the same mesh and colours on every
machine (numpy ``default_rng(seed)`` only). Kinds: ``box``, ``cylinder``, ``cone``, ``torus``,
``capsule``, ``mug`` (cylinder + handle), ``lblock`` (two boxes), ``dumbbell``. Sizes are drawn
in 70 .. 180 mm (largest extent); the origin is the bounding-box centre and on the object (the
templates look at it). The colours (2-3 random colours in stripes / checks / bands along random
directions plus a gradient) break the shapes' geometric symmetry, so no symmetry is declared.
"""

from __future__ import annotations

import numpy as np

from .geometry import geometry_digest

COLOUR_ATTRIBUTE = "Col"  # the per-vertex colour attribute of generated meshes

KINDS = ("box", "cylinder", "cone", "torus", "capsule", "mug", "lblock", "dumbbell")


def parse(name: str) -> tuple[str, int]:
    """``"proc:box:3"`` -> ("box", 3); ValueError for anything else."""
    parts = name.split(":")
    if len(parts) != 3 or parts[0] != "proc" or parts[1] not in KINDS or not parts[2].isdigit():
        raise ValueError(f"procedural object {name!r}: expected proc:KIND:SEED with KIND one of "
                         f"{', '.join(KINDS)}")
    return parts[1], int(parts[2])


def _grid_box(size, n=8):
    """Box of ``size`` (3,) centred on 0, each face an n x n grid of quads -> (V, 3), (F, 3)."""
    verts, faces = [], []
    s = np.asarray(size, float) / 2.0
    u = np.linspace(-1.0, 1.0, n + 1)
    for axis in range(3):
        for sign in (-1.0, 1.0):
            a, b = [i for i in range(3) if i != axis]
            uu, vv = np.meshgrid(u, u, indexing="ij")
            p = np.zeros((n + 1, n + 1, 3))
            p[..., axis] = sign * s[axis]
            p[..., a] = uu * s[a]
            p[..., b] = vv * s[b]
            base = sum(len(v) for v in verts)
            verts.append(p.reshape(-1, 3))
            idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1) + base
            q = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1)
            q = q.reshape(-1, 4)
            if sign * (1 if (b - a) % 3 == 1 else -1) < 0:
                q = q[:, ::-1]
            faces.append(np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]]))
    return np.concatenate(verts), np.concatenate(faces)


def _revolve(profile_rz, segments=48, close=True):
    """Surface of revolution about z of a (K, 2) profile (r, z); caps where r == 0 collapse."""
    prof = np.asarray(profile_rz, float)
    phi = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    r, z = prof[:, 0], prof[:, 1]
    v = np.stack([r[:, None] * np.cos(phi)[None], r[:, None] * np.sin(phi)[None],
                  np.repeat(z[:, None], segments, 1)], -1).reshape(-1, 3)
    idx = np.arange(len(prof) * segments).reshape(len(prof), segments)
    nxt = np.roll(idx, -1, axis=1)
    a, b, c, d = idx[:-1], nxt[:-1], nxt[1:], idx[1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                            np.stack([a, c, d], -1).reshape(-1, 3)])
    if close:  # fan caps at the ends that are not points
        extra_v, extra_f = [], []
        for row, zc in ((0, z[0]), (len(prof) - 1, z[-1])):
            if r[row] > 1e-9:
                centre = len(v) + len(extra_v)
                extra_v.append([0.0, 0.0, zc])
                ring = idx[row]
                tri = np.stack([np.full(segments, centre), np.roll(ring, -1), ring], -1)
                extra_f.append(tri if row == 0 else tri[:, ::-1])
        if extra_v:
            v = np.concatenate([v, np.asarray(extra_v)])
            faces = np.concatenate([faces, *extra_f])
    return v, faces


def _torus(R, r, seg=48, tube=20, centre=(0, 0, 0), axis=2):
    a = np.linspace(0, 2 * np.pi, seg, endpoint=False)
    b = np.linspace(0, 2 * np.pi, tube, endpoint=False)
    A, B = np.meshgrid(a, b, indexing="ij")
    x = (R + r * np.cos(B)) * np.cos(A)
    y = (R + r * np.cos(B)) * np.sin(A)
    z = r * np.sin(B)
    v = np.stack([x, y, z], -1).reshape(-1, 3)
    if axis == 1:  # ring in the xz plane
        v = v[:, [0, 2, 1]]
    v = v + np.asarray(centre, float)
    idx = np.arange(seg * tube).reshape(seg, tube)
    i1, j1 = np.roll(idx, -1, 0), np.roll(idx, -1, 1)
    ij1 = np.roll(i1, -1, 1)
    f = np.concatenate([np.stack([idx, i1, ij1], -1).reshape(-1, 3),
                        np.stack([idx, ij1, j1], -1).reshape(-1, 3)])
    return v, f


def _merge(*parts):
    verts, faces, base = [], [], 0
    for v, f in parts:
        verts.append(v)
        faces.append(f + base)
        base += len(v)
    return np.concatenate(verts), np.concatenate(faces)


def _colours(v: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Linear RGB (V, 3): a random 2-3 colour pattern along a random direction + gradient."""
    palette = rng.uniform(0.05, 0.9, (3, 3))
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    span = max(float(np.ptp(v @ direction)), 1e-6)
    x = (v @ direction - (v @ direction).min()) / span
    pattern = rng.integers(3)
    freq = rng.uniform(2.0, 6.0)
    if pattern == 0:  # stripes
        k = (np.floor(x * freq * 2) % 2).astype(int)
    elif pattern == 1:  # checks in two directions
        d2 = np.cross(direction, rng.normal(size=3))
        d2 /= np.linalg.norm(d2)
        y = (v @ d2) / span
        k = ((np.floor(x * freq) + np.floor(y * freq)) % 2).astype(int)
    else:  # three bands
        k = np.minimum((x * 3).astype(int), 2)
    rgb = palette[k]
    grad = 0.75 + 0.25 * ((v[:, 2] - v[:, 2].min()) / max(float(np.ptp(v[:, 2])), 1e-6))
    return np.clip(rgb * grad[:, None], 0.0, 1.0)


def make(kind: str, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices (V, 3) mm, triangles (F, 3) int, linear RGB colours (V, 3)) of one shape."""
    rng = np.random.default_rng([int(seed), KINDS.index(kind)])
    size = rng.uniform(70.0, 180.0)
    if kind == "box":
        v, f = _grid_box(size * np.array([1.0, *rng.uniform(0.35, 1.0, 2)]))
    elif kind == "cylinder":
        r, h = size * rng.uniform(0.2, 0.5), size
        v, f = _revolve([[r, -h / 2], [r, -h / 6], [r, h / 6], [r, h / 2]])
    elif kind == "cone":
        r, h = size * rng.uniform(0.25, 0.5), size
        v, f = _revolve([[r, -h / 2], [r * 0.66, -h / 6], [r * 0.33, h / 6], [0.0, h / 2]])
    elif kind == "torus":
        R = size / 2 * rng.uniform(0.55, 0.7)
        v, f = _torus(R, size / 2 - R)
    elif kind == "capsule":
        r, h = size * rng.uniform(0.18, 0.3), size
        a = np.linspace(0, np.pi / 2, 8)
        lower = np.stack([r * np.sin(a), -h / 2 + r - r * np.cos(a)], 1)
        upper = np.stack([r * np.cos(a), h / 2 - r + r * np.sin(a)], 1)
        v, f = _revolve(np.concatenate([lower, upper]))
    elif kind == "mug":
        r, h = size * 0.3, size * 0.8
        body = _revolve([[r, -h / 2], [r, 0.0], [r, h / 2]])
        handle = _torus(h * 0.25, r * 0.2, 32, 12, centre=(r, 0.0, 0.0), axis=1)
        v, f = _merge(body, handle)
    elif kind == "lblock":
        a = size * rng.uniform(0.3, 0.45)
        v1, f1 = _grid_box([size, a, a])
        v2, f2 = _grid_box([a, a, size * 0.7])
        v2 = v2 + np.array([(size - a) / 2, 0.0, size * 0.35 - a / 2])
        v, f = _merge((v1, f1), (v2, f2))
    else:  # dumbbell
        r = size * 0.2
        bar = _revolve([[r * 0.35, -size * 0.3], [r * 0.35, size * 0.3]])
        b1 = _grid_box([2 * r, 2 * r, 2 * r])
        b2 = (b1[0] + [0, 0, size * 0.4], b1[1])
        b1 = (b1[0] - [0, 0, size * 0.4], b1[1])
        v, f = _merge(bar, b1, b2)
    v = v - (v.min(0) + v.max(0)) / 2.0
    # a random orientation of the pattern, not of the object frame (z stays the shape's axis)
    return v, f.astype(np.int64), _colours(v, rng)


def create(name: str, scene):
    """Create ``proc:KIND:SEED`` in the scene (vertices in mm, like a mm mesh file); returns
    (object, sha256 of geometry)."""
    import bpy


    kind, seed = parse(name)
    v, f, rgb = make(kind, seed)
    mesh = bpy.data.meshes.new(name.replace(":", "_"))
    mesh.from_pydata(v.tolist(), [], f.tolist())
    mesh.update()
    attr = mesh.color_attributes.new(COLOUR_ATTRIBUTE, "FLOAT_COLOR", "POINT")
    rgba = np.concatenate([rgb, np.ones((len(rgb), 1))], 1).astype(np.float32)
    attr.data.foreach_set("color", rgba.ravel())
    mesh.color_attributes.active_color = attr
    obj = bpy.data.objects.new(name.replace(":", "_"), mesh)
    scene.collection.objects.link(obj)
    return obj, geometry_digest(v, f)
