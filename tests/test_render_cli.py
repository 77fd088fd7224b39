"""Command line: every bad input gives a clear message naming the object and the cause, exit
code 2, and leaves no bank and no OUT.partial behind. Runs ``blender_templates.cli.main``
in-process (one bpy session for all cases) plus one real subprocess for the exit status."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_render_util import box_mesh, needs_bpy, run_render, validate, write_box, write_ply

pytestmark = [pytest.mark.render, needs_bpy]
TINY = ["--preset", "custom", "--level", "0", "--hemisphere", "upper", "--size", "32",
        "--samples", "4", "--quiet"]


def _main(args, capsys):
    from blender_templates.cli import main

    code = main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.out + captured.err


def _assert_refused(tmp_path, capsys, args, *expected, code=2):
    out = tmp_path / "bank.h5"
    rc, text = _main([*args, "--out", out], capsys)
    assert rc == code, text
    for piece in expected:
        assert piece in text, text
    assert not out.exists() and not (tmp_path / "bank.h5.partial").exists()
    return text


def test_missing_file(tmp_path, capsys):
    _assert_refused(tmp_path, capsys, ["--models", tmp_path / "obj_000001.ply", *TINY],
                    "no such file")


def test_unsupported_format(tmp_path, capsys):
    path = tmp_path / "cat.fbx"
    path.write_text("x")
    _assert_refused(tmp_path, capsys, ["--models", path, *TINY], "unsupported mesh format",
                    "'.fbx'")


def test_empty_mesh(tmp_path, capsys):
    path = write_ply(tmp_path / "obj_000004.ply", np.zeros((0, 3)), [])
    _assert_refused(tmp_path, capsys, ["--models", path, *TINY], "obj 4", "obj_000004.ply")


def test_degenerate_mesh(tmp_path, capsys):
    v = np.array([[0, 0, 0], [10, 0, 0], [20, 0, 0.0]])  # collinear: no area
    path = write_ply(tmp_path / "obj_000002.ply", v, [(0, 1, 2)])
    _assert_refused(tmp_path, capsys, ["--models", path, *TINY], "obj 2", "degenerate mesh")


def test_nan_vertices(tmp_path, capsys):
    v, f = box_mesh()
    v[3, 1] = np.nan
    path = write_ply(tmp_path / "obj_000003.ply", v, f)
    _assert_refused(tmp_path, capsys, ["--models", path, *TINY], "obj 3", "NaN")


def test_implausible_units(tmp_path, capsys):
    write_box(tmp_path / "obj_000001.ply")  # 78 mm across
    (tmp_path / "models_info.json").write_text(json.dumps({"1": {"diameter": 7.8}}))
    _assert_refused(tmp_path, capsys, ["--models", tmp_path, *TINY], "obj 1",
                    "implausible units", "7.8 mm")
    write_box(tmp_path / "obj_000001.ply", size_mm=(6e6, 4e6, 3e6))  # 7 km, no models_info
    (tmp_path / "models_info.json").unlink()
    _assert_refused(tmp_path, capsys, ["--models", tmp_path, "--units", "mm", *TINY],
                    "implausible units")


def test_missing_texture(tmp_path, capsys):
    path = write_box(tmp_path / "obj_000008.ply", comments=["TextureFile obj_000008.png"])
    _assert_refused(tmp_path, capsys, ["--models", path, *TINY], "obj 8", "missing texture",
                    "obj_000008.png")


def test_object_outside_the_crop(tmp_path, capsys):
    path = write_box(tmp_path / "obj_000005.ply", size_mm=(900.0, 700.0, 500.0))
    _assert_refused(tmp_path, capsys, ["--models", path, "--units", "mm", *TINY], "obj 5",
                    "outside")


def test_origin_off_the_object_needs_recenter(tmp_path, capsys):
    v, f = box_mesh()
    path = write_ply(tmp_path / "obj_000006.ply", v + [0, 0, 95.0], f)
    _assert_refused(tmp_path, capsys, ["--models", path, "--units", "mm", *TINY], "obj 6",
                    "--recenter")


def test_unwritable_output_folder(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    rc, text = _main(["--models", "builtin:suzanne", *TINY, "--out", blocker / "bank.h5"],
                     capsys)
    assert rc == 2 and "cannot create the output folder" in text
    assert not (blocker / "bank.h5.partial").exists()


def test_missing_output_folder_is_created(tmp_path, capsys):
    out = tmp_path / "new" / "deeper" / "bank.h5"
    rc, text = _main(["--models", "builtin:suzanne", *TINY, "--out", out], capsys)
    assert rc == 0 and out.is_file(), text


@pytest.mark.parametrize("args, expected", [
    (["--preset", "lm", "--level", "3"], "--level goes with --preset custom"),
    (["--preset", "custom"], "needs --level and --hemisphere"),
    (["--preset", "custom", "--level", "9", "--hemisphere", "upper"], "level"),
    (["--num-shards", "2", "--shard-index", "2"], "shard-index"),
    (["--set", "sampels=3"], "did you mean samples"),
    (["--K", "500,500,32,32"], "--full-frame"),
])
def test_bad_arguments(tmp_path, capsys, args, expected):
    _assert_refused(tmp_path, capsys, ["--models", "builtin:suzanne", "--size", "32", *args],
                    expected)


def test_argparse_errors_exit_2(capsys):
    from blender_templates.cli import main

    for args in (["--models", "builtin:suzanne"], ["--models", "x", "--out", "y",
                                                   "--preset", "nope"]):
        with pytest.raises(SystemExit) as exc:
            main(args)
        assert exc.value.code == 2


def test_existing_output_needs_overwrite(tmp_path, capsys):
    out = tmp_path / "bank.h5"
    out.write_text("old")
    rc, text = _main(["--models", "builtin:suzanne", *TINY, "--out", out], capsys)
    assert rc == 2 and "--overwrite" in text and out.read_text() == "old"


def test_subprocess_exit_codes_and_summary(tmp_path):
    bad = run_render(["--models", tmp_path / "missing.ply", *TINY, "--out", tmp_path / "b.h5"])
    assert bad.returncode == 2 and "no such file" in bad.stderr
    out = tmp_path / "torus.h5"
    ok = run_render(["--models", "builtin:torus", *TINY, "--out", out])
    assert ok.returncode == 0, ok.stderr
    assert "6 templates" in ok.stdout and "templates/s" in ok.stdout and "MiB" in ok.stdout
    assert "Saved:" not in ok.stdout  # Blender's chatter is silenced
    assert validate(out).returncode == 0
    assert "torus" in ok.stdout or out.exists()
