"""Banks from real and built-in meshes: validation, object metadata, shards + merge, resume after
a SIGKILL, and the local parallel launcher."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
from test_render_util import LM_MODELS, ROOT, SCRIPT, needs_bpy, needs_shared, run_render, validate

from posekit.geometry.sphere import ViewpointSpec
from template_bank import Bank, merge_banks
from template_bank.h5util import sha256_file

pytestmark = [pytest.mark.render, needs_bpy]
TINY = ["--preset", "custom", "--level", "0", "--hemisphere", "upper", "--samples", "4",
        "--quiet"]


def _keys(bank: Bank) -> list[tuple]:
    cols = [bank.read(n) for n in ("obj_id", "level", "view_id", "inplane_deg")]
    return list(zip(*(c.tolist() for c in cols), strict=True))


def test_lm_bank_of_can_and_cat_validates(tmp_path):
    needs_shared()
    out = tmp_path / "lm.h5"
    proc = run_render(["--models", LM_MODELS, "--obj-ids", "5,6", *TINY, "--size", "48",
                       "--out", out])
    assert proc.returncode == 0, proc.stderr
    check = validate(out)
    assert check.returncode == 0 and "OK" in check.stdout, check.stdout + check.stderr
    info = json.loads((LM_MODELS / "models_info.json").read_text())
    with Bank(out) as bank:
        assert [o.name for o in bank.objects] == ["can", "cat"]
        for obj in bank.objects:
            assert obj.diameter_mm == pytest.approx(info[str(obj.obj_id)]["diameter"])
            assert obj.mesh_sha256 == sha256_file(LM_MODELS / f"obj_{obj.obj_id:06d}.ply")
            assert obj.mesh_units == "mm"
        assert bank.read("obj_id").tolist() == [5] * 6 + [6] * 6
        assert bank.read("rgb").shape == (12, 48, 48, 3)
        assert bank.read("mask").sum(axis=(1, 2)).min() > 50


def _job(out, **kw):
    from blender_templates.objects.sources import discover
    from blender_templates.templates.job import Job

    return Job(discover("builtin:suzanne"), ViewpointSpec(1, "upper", 1), out, progress=False,
               **kw)


def test_shards_merge_into_the_single_run_bank(tmp_path):
    from blender_templates.config import make_config
    from blender_templates.templates.job import run_job

    cfg = make_config({"size_px": 32, "samples": 4})
    single = run_job(_job(tmp_path / "single.h5"), cfg).out
    shards = [run_job(_job(tmp_path / f"s{i}.h5", num_shards=3, shard_index=i), cfg).out
              for i in range(3)]
    merged = merge_banks(tmp_path / "merged.h5", shards)
    assert validate(merged).returncode == 0
    with Bank(single) as a, Bank(merged) as b:
        assert _keys(a) == _keys(b) and len(a) == 16
        np.testing.assert_array_equal(a.read("R_m2c"), b.read("R_m2c"))
        # Same seed, same pose, same pixels: the shards render exactly what the single run did.
        np.testing.assert_array_equal(a.read("mask"), b.read("mask"))
    sizes = []
    for s in shards:
        with Bank(s) as bank:
            sizes.append(len(bank))
    assert sum(sizes) == 16 and max(sizes) - min(sizes) <= 1


def _rows_committed(partial) -> int:
    try:
        with h5py.File(partial, "r", locking=False) as h5:
            return int(h5["templates"].attrs["rows_committed"])
    except (OSError, KeyError):
        return -1


def test_resume_after_sigkill_loses_and_duplicates_nothing(tmp_path):
    out = tmp_path / "bank.h5"
    args = ["--models", "builtin:suzanne", "--preset", "custom", "--level", "2", "--hemisphere",
            "upper", "--size", "32", "--samples", "16", "--set", "batch_rows=2", "--quiet",
            "--out", str(out)]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "HDF5_USE_FILE_LOCKING": "FALSE"}
    proc = subprocess.Popen([sys.executable, str(SCRIPT), *args], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    partial = tmp_path / "bank.h5.partial"
    deadline = time.time() + 120
    # SIGKILL must land where the file on disk is consistent: a kill in the middle of an HDF5
    # metadata write damages the file (the writer then says so and starts over, which is right
    # but not what this test checks). So: stop the writer, look at the file, kill only if it
    # reads with >= 6 committed rows, else let it go on and look again.
    while time.time() < deadline and proc.poll() is None:
        if partial.exists():
            proc.send_signal(signal.SIGSTOP)
            if _rows_committed(partial) >= 6:
                break
            proc.send_signal(signal.SIGCONT)
        time.sleep(0.05)
    assert proc.poll() is None, "the render finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not out.exists() and partial.exists()
    killed_at = _rows_committed(partial)
    assert 6 <= killed_at < 71
    resumed = run_render([*args, "--resume"])
    assert resumed.returncode == 0, resumed.stderr
    assert f"({71 - killed_at} rendered now)" in resumed.stdout, resumed.stdout
    assert validate(out).returncode == 0 and not partial.exists()
    with Bank(out) as bank:
        keys = _keys(bank)
    expected = ViewpointSpec(2, "upper", 1).views()
    assert len(keys) == len(set(keys)) == 71
    assert [k[2] for k in keys] == expected.view_id.tolist()
    again = run_render([*args, "--resume"])  # a finished bank: nothing to do
    assert again.returncode == 0 and "(0 rendered now)" in again.stdout, again.stderr


def test_local_launcher_renders_shards_and_merges(tmp_path):
    out = tmp_path / "bank.h5"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-m", "blender_templates.launch", "--jobs", "2", "--",
                           "--models", "builtin:torus", *TINY, "--size", "32", "--out",
                           str(out)], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "6 templates from 2 shards" in proc.stdout
    assert validate(out).returncode == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bank.h5"]  # shards removed
    with Bank(out) as bank:
        assert bank.objects[0].is_symmetric  # the torus is symmetric about z


def test_ray_launcher_when_ray_is_installed(tmp_path):
    pytest.importorskip("ray", reason="ray is not installed (optional 'cluster' extra)")
    from blender_templates.launch.ray_tasks import main

    out = tmp_path / "bank.h5"
    assert main(["--jobs", "2", "--", "--models", "builtin:torus", *TINY, "--size", "32",
                 "--out", str(out)]) == 0
    assert validate(out).returncode == 0


def test_ray_launcher_retries_and_resumes_a_failed_shard(tmp_path, monkeypatch):
    pytest.importorskip("ray", reason="ray is not installed (optional 'cluster' extra)")
    import blender_templates.launch.ray_tasks as ray_launch

    real = ray_launch.shard_command
    flag = tmp_path / "failed"

    def flaky(render_args, shard, index, *rest):
        # Each shard's first attempt dies with a run-time failure (exit 1), as a lost worker.
        script = f'if [ ! -e {flag}{index} ]; then touch {flag}{index}; exit 1; fi; exec "$@"'
        return ["bash", "-c", script, "shard", *real(render_args, shard, index, *rest)]

    monkeypatch.setattr(ray_launch, "shard_command", flaky)
    out = tmp_path / "bank.h5"
    assert ray_launch.main(["--jobs", "2", "--retries", "1", "--", "--models", "builtin:torus",
                            *TINY, "--size", "32", "--out", str(out)]) == 0
    assert (tmp_path / "failed0").exists() and (tmp_path / "failed1").exists()
    assert validate(out).returncode == 0
    for index in (0, 1):  # without retries the same failures end the launch with status 1
        (tmp_path / f"failed{index}").unlink()
    out.unlink()
    assert ray_launch.main(["--jobs", "2", "--retries", "0", "--", "--models", "builtin:torus",
                            *TINY, "--size", "32", "--out", str(out)]) == 1


def test_full_frame_bank_stores_the_camera_K(tmp_path):
    from blender_templates.config import LINEMOD_K, make_config
    from blender_templates.objects.sources import discover
    from blender_templates.templates.job import Job, run_job

    job = Job(discover("builtin:torus"), ViewpointSpec(0, "upper", 1), tmp_path / "ff.h5",
              progress=False)
    out = run_job(job, make_config({"full_frame": True, "samples": 4})).out
    assert validate(out).returncode == 0
    with Bank(out) as bank:
        assert bank.image_size == (480, 640)
        np.testing.assert_array_equal(bank.read("K")[0], np.array(LINEMOD_K))
        mask = bank.read("mask")[0].astype(bool)
    ys, xs = np.nonzero(mask)
    # The torus is centred on its origin, which projects to the principal point.
    assert abs(xs.mean() - LINEMOD_K[0][2]) < 1.5 and abs(ys.mean() - LINEMOD_K[1][2]) < 1.5
