"""Other runtimes and engines: Workbench preview (EGL), Debian's Blender 3.4 binary, and the
messages of scripts/render.py when h5py or bpy is missing."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest
from test_render_util import LM_MODELS, ROOT, SCRIPT, needs_bpy, needs_shared, validate

from posekit.geometry.sphere import ViewpointSpec
from template_bank import Bank

BLENDER = shutil.which("blender")
TINY = ["--preset", "custom", "--level", "0", "--hemisphere", "upper", "--size", "32",
        "--samples", "4", "--quiet"]
needs_blender = pytest.mark.skipif(BLENDER is None, reason="no `blender` binary on PATH "
                                                           "(apt-get install blender)")
# Debian's blender links the system libpython and takes its stdlib from the first python3.11 on
# PATH: with pyenv's first it finds no numpy. Put the system Python first for the binary.
BLENDER_ENV = {**os.environ, "PATH": f"/usr/bin:{os.environ.get('PATH', '')}"}


@pytest.mark.render
@needs_bpy
def test_workbench_bank_validates(tmp_path):
    from blender_templates.config import make_config
    from blender_templates.objects.sources import discover
    from blender_templates.templates.job import Job, run_job

    job = Job(discover("builtin:suzanne"), ViewpointSpec(0, "upper", 2), tmp_path / "wb.h5",
              progress=False)
    result = run_job(job, make_config({"size_px": 32, "engine": "workbench"}))
    assert result.engine["engine"] == "workbench"
    assert validate(result.out).returncode == 0
    with Bank(result.out) as bank:
        assert len(bank) == 12 and bank.read("rgb").max() > 50


def _fake_module(tmp_path, module="h5py"):
    fake = tmp_path / "fake"
    fake.mkdir(exist_ok=True)
    (fake / f"{module}.py").write_text(f"raise ImportError('simulated: no {module}')\n")
    return fake


@pytest.mark.render
@needs_blender
def test_blender_binary_renders_a_bank(tmp_path):
    out = tmp_path / "torus.h5"
    proc = subprocess.run([BLENDER, "--background", "--factory-startup", "--python",
                           str(SCRIPT), "--", "--models", "builtin:torus", *TINY, "--out",
                           str(out)], cwd=ROOT, env=BLENDER_ENV, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "done (cycles, Blender" in proc.stdout
    assert validate(out).returncode == 0
    bad = subprocess.run([BLENDER, "--background", "--factory-startup", "--python",
                          str(SCRIPT), "--", "--models", "nope.ply", *TINY, "--out",
                          str(tmp_path / "x.h5")], cwd=ROOT, env=BLENDER_ENV,
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "no such file" in bad.stderr


@needs_blender
def test_blender_binary_renders_the_linemod_models(tmp_path):
    needs_shared()
    out = tmp_path / "lm.h5"
    proc = subprocess.run([BLENDER, "--background", "--factory-startup", "--python",
                           str(SCRIPT), "--", "--models", str(LM_MODELS), "--obj-ids", "5,6",
                           *TINY, "--out", str(out)], cwd=ROOT, env=BLENDER_ENV,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert validate(out).returncode == 0
    with Bank(out) as bank:
        assert bank.object_ids == [5, 6] and len(bank) == 12
        assert bank.versions["blender"].startswith("3.4")
        assert [o.mesh_sha256 != "" for o in bank.objects] == [True, True]


@needs_blender
def test_blender_binary_without_h5py_says_how_to_install_it(tmp_path):
    env = {**BLENDER_ENV, "PYTHONPATH": str(_fake_module(tmp_path))}
    proc = subprocess.run([BLENDER, "--background", "--factory-startup", "--python",
                           str(SCRIPT), "--", "--models", "builtin:torus", "--out",
                           str(tmp_path / "x.h5")], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode != 0
    assert "has no h5py" in proc.stderr, proc.stderr[-2000:]
    assert "apt-get install python3-h5py" in proc.stderr


@pytest.mark.parametrize("module, pip", [("h5py", "h5py"),
                                         ("cv2", "opencv-contrib-python-headless==4.10.0.84")])
def test_python_without_a_module_says_how_to_install_it(tmp_path, module, pip):
    env = {**os.environ, "PYTHONPATH": str(_fake_module(tmp_path, module))}
    proc = subprocess.run([sys.executable, str(SCRIPT), "--models", "builtin:torus", "--out",
                           str(tmp_path / "x.h5")], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 1
    assert f"has no {module}" in proc.stderr, proc.stderr
    assert f"{sys.executable} -m pip install {pip}" in proc.stderr, proc.stderr
