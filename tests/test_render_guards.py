"""Guards of the render command line: one writer per --out, options that do not apply, inputs
that must not be overwritten, bad PLY headers and config files as one-line messages, and
Ctrl-C (exit 130). Real Blender renders, kept tiny (16-32 px, builtin:torus, few samples)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import h5py
import pytest
from test_render_util import (
    ROOT,
    SCRIPT,
    box_mesh,
    needs_bpy,
    run_render,
    validate,
    write_box,
    write_ply,
)

from template_bank import load_bank
from template_bank.lock import lock_path, read_owner

pytestmark = [pytest.mark.render, needs_bpy]
TINY = ["--preset", "custom", "--level", "0", "--hemisphere", "upper", "--size", "32",
        "--samples", "4", "--quiet"]
# Long enough to be caught while running: 71 views at 16 px, one sample.
SLOW = ["--models", "builtin:torus", "--preset", "custom", "--level", "2", "--hemisphere",
        "upper", "--size", "16", "--samples", "1", "--threads", "1", "--quiet"]


def _main(args, capsys):
    from blender_templates.cli import main

    code = main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.out + captured.err


def _nothing_left(out):
    return not any(p.exists() for p in (out, out.with_name(out.name + ".partial"),
                                        lock_path(out)))


@pytest.mark.parametrize("args, expected", [
    (["--full-frame", "--box-side-mm", "150"], "--box-side-mm does not apply with --full-frame"),
    (["--full-frame", "--size", "64"], "--size does not apply with --full-frame"),
    (["--set", "full_frame=true", "--box-side-mm", "150"], "--box-side-mm does not apply"),
    (["--mode", "queries", "--preset", "tless"], "--preset does not apply to --mode queries"),
    (["--mode", "queries", "--level", "2", "--inplane", "render"],
     "--level, --inplane do not apply to --mode queries"),
    (["--engine", "workbench", "--samples", "4"], "--samples applies to --engine cycles"),
    (["--set", "engine=workbench", "--denoise", "on", "--seed", "3"],
     "--denoise, --seed apply to --engine cycles"),
    (["--units", "cm"], "--units cm does not apply to --models builtin:torus"),
])
def test_options_that_do_not_apply_are_refused(tmp_path, capsys, args, expected):
    out = tmp_path / "bank.h5"
    code, text = _main(["--models", "builtin:torus", *args, "--out", out], capsys)
    assert code == 2 and expected in text, text
    assert _nothing_left(out)


def test_out_equal_to_an_input_mesh_is_refused(tmp_path, capsys):
    mesh = write_box(tmp_path / "obj_000001.ply")
    before = mesh.read_bytes()
    code, text = _main(["--models", mesh, *TINY, "--overwrite", "--out", mesh], capsys)
    assert code == 2 and f"--out {mesh} is an input of obj 1" in text, text
    assert mesh.read_bytes() == before and not lock_path(mesh).exists()


@pytest.mark.parametrize("which", ["config", "models_info"])
def test_out_equal_to_another_input_is_refused(tmp_path, capsys, which):
    mesh = write_box(tmp_path / "obj_000001.ply")
    config = tmp_path / "config.json"
    config.write_text(json.dumps({"grey": 0.3}))
    info = tmp_path / "models_info.json"
    info.write_text(json.dumps({"1": {"diameter": 78.1}}))
    victim = config if which == "config" else info
    before = {p: p.read_bytes() for p in (mesh, config, info)}
    code, text = _main(["--models", mesh, *TINY, "--config", config, "--overwrite", "--out",
                        victim], capsys)
    assert code == 2 and f"--out {victim} is an input of" in text, text
    assert str(victim) in text.split("is an input of")[1]
    assert {p: p.read_bytes() for p in before} == before and not lock_path(victim).exists()
    assert not victim.with_name(victim.name + ".partial").exists()


def test_zero_symmetry_axis_in_models_info_is_refused(tmp_path, capsys):
    (tmp_path / "models").mkdir()
    write_box(tmp_path / "models" / "obj_000001.ply")
    info = tmp_path / "models" / "models_info.json"
    info.write_text(json.dumps({"1": {"diameter": 78.1, "symmetries_continuous": [
        {"axis": [0, 0, 0], "offset": [0, 0, 0]}]}}))
    out = tmp_path / "bank.h5"
    code, text = _main(["--models", tmp_path / "models", *TINY, "--out", out], capsys)
    assert code == 2 and f"{info}" in text and "axis [0, 0, 0] is not a finite" in text, text
    assert _nothing_left(out)


def test_full_disk_and_read_only_folder_are_one_line(tmp_path, capsys):
    import tmpfs

    with tmpfs.mounted(tmp_path / "disk", "4m") as disk:
        tmpfs.filler(disk, 100 * 1024)
        out = disk / "bank.h5"
        code, text = _main(["--models", "builtin:torus", *TINY, "--out", out], capsys)
        assert code == 1 and f"{out}.partial: disk full" in text and "MB are free" in text, text
        assert "Traceback" not in text and "rerun with --resume" not in text
        assert _nothing_left(out)
    with tmpfs.mounted(tmp_path / "ro", "1m", readonly=True) as ro:
        out = ro / "bank.h5"
        code, text = _main(["--models", "builtin:torus", *TINY, "--out", out], capsys)
        assert code == 2 and f"--out {out}: the folder {ro} is not writable" in text, text
        assert "Traceback" not in text and ".partial kept" not in text


def test_models_folder_without_models_info_warns_by_name(tmp_path, capsys):
    (tmp_path / "models").mkdir()
    write_box(tmp_path / "models" / "obj_000001.ply")
    out = tmp_path / "bank.h5"
    code, text = _main(["--models", tmp_path / "models", *TINY, "--out", out], capsys)
    assert code == 0, text
    assert f"warning: {tmp_path / 'models'} has no models_info.json" in text
    assert "no symmetries" in text and validate(out).returncode == 0


def test_bad_ply_header_is_a_message_not_an_abort(tmp_path):
    v, f = box_mesh()
    mesh = write_ply(tmp_path / "obj_000003.ply", v, f)
    mesh.write_bytes(mesh.read_bytes().replace(b"element vertex 8", b"element vertex abc"))
    out = tmp_path / "bank.h5"
    run = run_render(["--models", mesh, *TINY, "--out", out])
    assert run.returncode == 2, run.stderr  # was 134 (Blender's importer aborted)
    assert f"obj 3 (obj_000003, {mesh}): bad PLY header, line 3 'element vertex abc'" \
        in run.stderr, run.stderr
    assert "Traceback" not in run.stderr and _nothing_left(out)


def test_truncated_binary_ply_is_refused(tmp_path, capsys):
    head = (b"ply\nformat binary_little_endian 1.0\nelement vertex 100\nproperty float x\n"
            b"property float y\nproperty float z\nend_header\n")
    mesh = tmp_path / "obj_000002.ply"
    mesh.write_bytes(head + b"\0" * 120)  # 10 of 100 vertices
    out = tmp_path / "bank.h5"
    code, text = _main(["--models", mesh, *TINY, "--out", out], capsys)
    assert code == 2 and "truncated PLY: the header declares 1200 bytes" in text, text
    assert str(mesh) in text and _nothing_left(out)


def test_config_file_errors_name_the_file_and_line(tmp_path, capsys):
    config = tmp_path / "config.json"
    config.write_text('{\n  "samples": 4,\n  "grey": 0.4,,\n}\n')
    out = tmp_path / "bank.h5"
    code, text = _main(["--models", "builtin:torus", "--config", config, "--out", out], capsys)
    assert code == 2 and f"--config {config}: not valid JSON at line 3, column" in text, text
    config.write_text(json.dumps({"sampels": 4}))
    code, text = _main(["--models", "builtin:torus", "--config", config, "--out", out], capsys)
    assert code == 2 and str(config) in text and "did you mean samples" in text, text
    config.write_text("[4]")
    code, text = _main(["--models", "builtin:torus", "--config", config, "--out", out], capsys)
    assert code == 2 and "expected a JSON object" in text, text
    assert _nothing_left(out)


def test_config_file_is_applied_and_flags_override_it(tmp_path, capsys):
    config = tmp_path / "config.json"
    config.write_text(json.dumps({"samples": 2, "grey": 0.3}))
    out = tmp_path / "bank.h5"
    args = [a for a in TINY if a not in ("--samples", "4")]
    code, text = _main(["--models", "builtin:torus", *args, "--config", config, "--set",
                        "grey=0.5", "--out", out], capsys)
    assert code == 0, text
    with load_bank(out) as bank:
        assert bank.config["render"]["samples"] == 2 and bank.config["render"]["grey"] == 0.5


def _start(args, env=None):
    env = {**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}
    return subprocess.Popen([sys.executable, str(SCRIPT), *map(str, args)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for(predicate, proc, timeout=120):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def _bank_writer_holds(out) -> bool:
    owner = read_owner(lock_path(out))  # None: no lock file
    return bool(owner) and not owner.get("what", "").startswith("render: checking")


def test_second_render_to_the_same_out_is_refused(tmp_path):
    out = tmp_path / "bank.h5"
    nolock = {"HDF5_USE_FILE_LOCKING": "FALSE"}  # as on cluster file systems
    first = _start([*SLOW, "--out", out], nolock)
    # the bank writer's lock, not the brief one of the --out check before it (argcheck): a
    # SIGSTOP between the two left no lock, and the second render ran (seen in CI under load)
    _wait_for(lambda: _bank_writer_holds(out), first)
    first.send_signal(signal.SIGSTOP)  # keep the first one mid-render, however fast it is
    try:
        second = _start([*SLOW, "--samples", "2", "--overwrite", "--out", out], nolock)
        _, second_err = second.communicate(timeout=240)
    finally:
        first.send_signal(signal.SIGCONT)
    stdout, stderr = first.communicate(timeout=240)
    assert second.returncode == 2, second_err
    assert f"{out}: is being written by pid {first.pid} on host {socket.gethostname()}" \
        in second_err and "will be replaced" not in second_err
    assert first.returncode == 0, stderr
    assert f"{out}: 71 templates" in stdout
    assert validate(out).returncode == 0 and not lock_path(out).exists()
    with load_bank(out) as bank:
        assert bank.config["render"]["samples"] == 1 and len(bank) == 71  # the first's rows


def _interrupt(proc, signum=signal.SIGINT):
    """A signal while the render is paused where the test saw it (no race with a fast render)."""
    proc.send_signal(signal.SIGSTOP)
    proc.send_signal(signum)
    proc.send_signal(signal.SIGCONT)
    return proc.communicate(timeout=120)[1]


def _rows(partial):
    try:
        with h5py.File(partial, "r", locking=False) as h5:
            return int(h5["templates"].attrs["rows_committed"])
    except (OSError, KeyError):
        return 0


@pytest.mark.parametrize("signum, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_ctrl_c_exits_130_and_keeps_a_resumable_partial(tmp_path, signum, code):
    out = tmp_path / "bank.h5"
    partial = out.with_name(out.name + ".partial")
    proc = _start([*SLOW, "--set", "batch_rows=4", "--out", out])
    _wait_for(lambda: _rows(partial) > 0, proc)
    stderr = _interrupt(proc, signum)  # SIGTERM: scancel or a SLURM time limit
    assert proc.returncode == code, stderr
    assert f"{partial} kept" in stderr and "--resume" in stderr, stderr
    assert partial.exists() and not out.exists() and not lock_path(out).exists()
    resumed = run_render([*SLOW, "--set", "batch_rows=4", "--resume", "--out", out])
    assert resumed.returncode == 0, resumed.stderr
    assert validate(out).returncode == 0 and len(load_bank(out)) == 71


def test_ctrl_c_before_any_row_is_committed_leaves_nothing(tmp_path):
    out = tmp_path / "bank.h5"
    proc = _start([*SLOW, "--set", "batch_rows=100000", "--out", out])  # commits at the end
    _wait_for(lambda: lock_path(out).exists(), proc)
    stderr = _interrupt(proc)
    assert proc.returncode == 130, stderr
    # removed by the CLI (no committed rows) or, if the writer was still creating it, by the
    # writer itself
    assert ("no rows were committed" in stderr and "removed" in stderr
            or "interrupted: nothing was written" in stderr), stderr
    assert _nothing_left(out)
