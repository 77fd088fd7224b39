"""The one PLY parser (posekit.bop.ply): the three body formats give the same mesh, vertex
attributes, polygons of several sizes, header and body errors naming the file and line, and
the renderer's checks (blender_templates.objects.sources) built on it."""

from __future__ import annotations

import numpy as np
import pytest

from posekit.bop.io import read_ply as read_ply_from_io
from posekit.bop.ply import PlyError, read_ply, read_ply_data, read_ply_header

# A tetrahedron in mm with normals, colours and texture coordinates (float, uchar, float).
VERTS = np.array([[0.0, 0.0, 0.0], [40.5, 0.0, 0.0], [0.0, 30.25, 0.0], [0.0, 0.0, -12.75]])
FACES = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
NORMALS = np.array([[-1.0, -1.0, -1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
COLOURS = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [10, 20, 30]], np.uint8)
UV = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.5, 0.5]])
VERTEX_PROPS = [("x", "float", "f4"), ("y", "float", "f4"), ("z", "float", "f4"),
                ("nx", "float", "f4"), ("ny", "float", "f4"), ("nz", "float", "f4"),
                ("red", "uchar", "u1"), ("green", "uchar", "u1"), ("blue", "uchar", "u1"),
                ("s", "float", "f4"), ("t", "float", "f4")]


def _header(fmt: str, n_faces: int = len(FACES)) -> bytes:
    lines = ["ply", f"format {fmt} 1.0", "comment TextureFile tex ture.png",
             f"element vertex {len(VERTS)}"]
    lines += [f"property {t} {n}" for n, t, _ in VERTEX_PROPS]
    lines += [f"element face {n_faces}", "property list uchar int vertex_indices", "end_header"]
    return ("\n".join(lines) + "\n").encode()


def _vertex_columns() -> np.ndarray:
    return np.concatenate([VERTS, NORMALS, COLOURS, UV], axis=1)


def write_binary(path, endian: str, faces=FACES):
    """The mesh as binary PLY, ``endian`` '<' or '>'; ``faces`` may be ragged."""
    fmt = {"<": "binary_little_endian", ">": "binary_big_endian"}[endian]
    rows = np.zeros(len(VERTS), [(n, endian + d) for n, _, d in VERTEX_PROPS])
    for j, (name, _, _) in enumerate(VERTEX_PROPS):
        rows[name] = _vertex_columns()[:, j]
    body = b"".join(np.array([len(f)], "u1").tobytes() + np.asarray(f, endian + "i4").tobytes()
                    for f in faces)
    path.write_bytes(_header(fmt, len(faces)) + rows.tobytes() + body)
    return path


def write_ascii(path, faces=FACES):
    rows = [" ".join(f"{v:g}" for v in row) for row in _vertex_columns()]
    rows += [" ".join(str(int(i)) for i in [len(f), *f]) for f in faces]
    path.write_bytes(_header("ascii", len(faces)) + ("\n".join(rows) + "\n").encode())
    return path


@pytest.fixture(params=["ascii", "<", ">"])
def any_format(request, tmp_path):
    if request.param == "ascii":
        return write_ascii(tmp_path / "m.ply")
    return write_binary(tmp_path / "m.ply", request.param)


def test_big_endian_equals_little_endian_and_ascii(tmp_path):
    ascii_mesh = read_ply(write_ascii(tmp_path / "a.ply"))
    little = read_ply(write_binary(tmp_path / "le.ply", "<"))
    big = read_ply(write_binary(tmp_path / "be.ply", ">"))
    assert big.vertices_mm.dtype == np.float64 and big.faces.dtype == np.int64
    for mesh in (ascii_mesh, little, big):
        np.testing.assert_array_equal(mesh.vertices_mm, VERTS)  # exact in float32
        np.testing.assert_array_equal(mesh.faces, FACES)
    np.testing.assert_array_equal(big.vertices_mm, little.vertices_mm)
    np.testing.assert_array_equal(big.faces, ascii_mesh.faces)
    # the byte order really differs: the big-endian body is not the little-endian one
    assert (tmp_path / "be.ply").read_bytes() != (tmp_path / "le.ply").read_bytes()


def test_vertex_attributes(any_format):
    mesh = read_ply(any_format)
    np.testing.assert_array_equal(mesh.normals, NORMALS)
    np.testing.assert_array_equal(mesh.colours, COLOURS)
    assert mesh.colours.dtype == np.uint8
    np.testing.assert_array_equal(mesh.texcoords, UV)
    assert read_ply_from_io is read_ply  # posekit.bop.io re-exports the one reader


def test_header_and_comments(any_format):
    header = read_ply_header(any_format)
    assert [(el.name, el.count) for el in header.elements] == [("vertex", 4), ("face", 4)]
    assert header.comments == ("TextureFile tex ture.png",)
    face = header.elements[1].properties[0]
    assert face.is_list and (face.count_dtype, face.dtype) == ("u1", "i4")


def test_polygons_of_several_sizes_are_lists_of_ints(tmp_path):
    ragged = [[0, 2, 1], [0, 1, 3, 2], [1, 2, 3]]
    for path in (write_ascii(tmp_path / "a.ply", ragged),
                 write_binary(tmp_path / "le.ply", "<", ragged),
                 write_binary(tmp_path / "be.ply", ">", ragged)):
        data = read_ply_data(path)
        faces = data.elements["face"]["vertex_indices"]
        assert isinstance(faces, list) and [f.tolist() for f in faces] == ragged
        assert all(f.dtype == np.int32 for f in faces)
        np.testing.assert_array_equal(data.elements["vertex"]["x"], VERTS[:, 0])
        with pytest.raises(PlyError, match=f"{path.name}: only triangle faces"):
            read_ply(path)
    quads = read_ply_data(write_binary(tmp_path / "q.ply", ">", [[0, 1, 2, 3]] * 2))
    assert quads.elements["face"]["vertex_indices"].shape == (2, 4)


def test_several_list_properties_per_face(tmp_path):
    """Per-face texture coordinates (a second list) beside the indices, binary big-endian."""
    head = (b"ply\nformat binary_big_endian 1.0\nelement vertex 3\nproperty double x\n"
            b"property double y\nproperty double z\nelement face 1\n"
            b"property list uchar uint vertex_indices\nproperty list uchar float texcoord\n"
            b"end_header\n")
    body = (np.eye(3).astype(">f8").tobytes() + b"\x03" + np.array([0, 1, 2], ">u4").tobytes()
            + b"\x06" + np.arange(6, dtype=">f4").tobytes())
    (tmp_path / "t.ply").write_bytes(head + body)
    mesh = read_ply(tmp_path / "t.ply")
    np.testing.assert_array_equal(mesh.vertices_mm, np.eye(3))
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2]])
    face = read_ply_data(tmp_path / "t.ply").elements["face"]
    np.testing.assert_array_equal(face["texcoord"], [np.arange(6)])


@pytest.mark.parametrize("edit, message", [
    (lambda b: b.replace(b"element vertex 4", b"element vertex abc"),
     "bad PLY header, line 4 'element vertex abc'"),
    (lambda b: b.replace(b"binary_big_endian", b"binary_middle_endian"),
     "bad PLY header, line 2"),
    (lambda b: b.replace(b"property float nx", b"property half nx"), "line 8 'property half nx'"),
    (lambda b: b.replace(b"comment", b"remark"), "line 3 'remark"),
    (lambda b: b.replace(b"end_header", b"end_hedder"), "line 18 'end_hedder': expected one"),
    (lambda b: b[:b.index(b"end_header")], "PLY header has no end_header"),
    (lambda b: b"plx" + b[3:], "not a PLY file"),
    (lambda b: b[:-40], "damaged PLY body"),
    (lambda b: b[:b.index(b"end_header") + 11 + 50], "truncated PLY: the header declares 140 "
                                                      "bytes of 4 vertex, 4 face data"),
])
def test_errors_name_the_file(tmp_path, edit, message):
    path = write_binary(tmp_path / "obj_000001.ply", ">")
    path.write_bytes(edit(path.read_bytes()))
    with pytest.raises(PlyError, match=message) as err:
        read_ply(path)
    assert str(err.value).startswith(f"{path}: ") and err.value.reason in str(err.value)


def test_missing_elements_and_bad_indices(tmp_path):
    path = tmp_path / "p.ply"
    path.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n"
                     b"property float y\nproperty float z\nend_header\n1 2 3\n")
    with pytest.raises(PlyError, match="needs 'vertex'"):
        read_ply(path)
    np.testing.assert_array_equal(read_ply_data(path).elements["vertex"]["z"], [3.0])
    write_ascii(path, [[0, 1, 9]])
    with pytest.raises(PlyError, match="face indices outside the vertex list"):
        read_ply(path)
    with pytest.raises(PlyError, match="not found"):
        read_ply(tmp_path / "none.ply")


def test_renderer_checks_use_the_same_parser(tmp_path):
    from blender_templates.errors import InputError
    from blender_templates.objects.sources import (
        check_ply_header,
        non_finite_vertices,
        ply_texture_file,
    )

    path = write_binary(tmp_path / "obj_000002.ply", ">")
    check_ply_header(path, "obj 2")
    assert ply_texture_file(path) == tmp_path / "tex ture.png"
    assert non_finite_vertices(path) == 0
    raw = bytearray(path.read_bytes())
    start = raw.index(b"end_header\n") + 11
    raw[start + 4:start + 8] = np.array([np.nan], ">f4").tobytes()  # vertex 0, y
    path.write_bytes(bytes(raw))
    assert non_finite_vertices(path) == 1  # big-endian NaN found
    ragged = write_binary(tmp_path / "obj_000003.ply", "<", [[0, 1, 2, 3]])
    assert non_finite_vertices(ragged) == 0  # quads: Blender imports them, so do the checks
    path.write_bytes(path.read_bytes().replace(b"element face 4", b"element face -4"))
    with pytest.raises(InputError, match="obj 2: bad PLY header, line 16 'element face -4'"):
        check_ply_header(path, "obj 2")
