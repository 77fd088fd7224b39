"""The main job (scripts/demo.py), reduced: real Blender renders, the shipped model on the real
BOP photographs and on unseen objects beside its frozen trunk, a short real training run, and a
report whose HTML page a headless browser opens with every image loaded. Without a usable bpy
it stops before writing anything, naming what is missing and how to install it."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
BOP = ROOT.parent / "shared" / "data" / "bop_mini"
SMALL = ["--queries", "2", "--epochs", "1", "--train-objects", "1000,1001", "--train-queries",
         "6", "--val-queries", "3", "--inplane-steps", "4"]


def _demo(out: Path, *extra, env=None, timeout=1800):
    return subprocess.run([sys.executable, "scripts/demo.py", "--out", str(out), *SMALL, *extra],
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=env)


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    pytest.importorskip("bpy")
    pytest.importorskip("torch")
    out = tmp_path_factory.mktemp("demo")
    proc = _demo(out, "--bop", str(BOP))
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return out, proc.stdout


@pytest.mark.slow
@pytest.mark.render
def test_the_report_opens_with_the_photos_and_the_headline_table(demo):
    out, stdout = demo
    assert f"report: {out / 'report.md'} and {out / 'report.html'}" in stdout
    md = (out / "report.md").read_text()
    first_table = md.index("| what | measured |")
    rows = md[first_table:].split("\n\n")[0].splitlines()[2:]
    assert any("unseen objects, occluded scenes: shipped model" in r for r in rows)
    assert any("its frozen trunk" in r for r in rows) and any("short training" in r for r in rows)
    if BOP.is_dir():
        pictures = re.findall(r"!\[[^\]]*\]\(photos/[^)]+overlays/[^)]+\.png\)", md[:first_table])
        assert len(pictures) == 4  # 3 LINEMOD frames + the Occlusion-LINEMOD frame
        from PIL import Image

        with Image.open(out / pictures[0].split("](")[1][:-1]) as im:
            assert im.width >= 640 and np.asarray(im).std() > 20  # a real photo, drawn on
        # the headline counts are those of the per-instance table
        inst = [r for r in md.splitlines() if re.match(r"\| lmo? \d+/\d+ \|", r)]
        assert len(inst) == 10
        for pose in ("coarse", "refined"):
            ok = sum(r.endswith("| yes |") for r in inst if f"| {pose} |" in r)
            assert any(f"{pose} pose | {ok} / 5 within 15 deg" in r for r in rows), rows
    stages = json.loads((out / "demo_log.json").read_text())["stages"]
    assert any(s["stage"].startswith("train the Base network") for s in stages)
    metrics = [json.loads(x) for x in (out / "training" / "run" / "metrics.jsonl")
               .read_text().splitlines()]
    assert [m["epoch"] for m in metrics if "acc15" in m] == [0, 1]


@pytest.mark.slow
@pytest.mark.render
def test_a_browser_shows_every_image_of_the_page(demo):
    from test_page import rendered_dom

    out, _ = demo
    html = (out / "report.html").read_text()
    n = html.count("<img ")
    assert n >= (5 if BOP.is_dir() else 1)
    dom = rendered_dom(out / "report.html")
    assert f'data-images="{n}/{n}"' in dom and "<table>" in dom
    assert "frozen trunk" in dom and "image failed" not in dom.split("<script>")[0]


@pytest.mark.slow
@pytest.mark.render
def test_a_second_run_resumes_every_stage(demo):
    out, _ = demo
    before = (out / "unseen" / "report_shipped" / "metrics.json").stat().st_mtime_ns
    proc = _demo(out, "--bop", str(BOP), timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    log = json.loads((out / "demo_log.json").read_text())["stages"]
    assert log and all(s.get("skipped") for s in log)
    assert (out / "unseen" / "report_shipped" / "metrics.json").stat().st_mtime_ns == before


@pytest.mark.parametrize("body, words", [
    ("raise ModuleNotFoundError(\"No module named 'bpy'\", name='bpy')",
     "needs Blender's bpy module (the render extra)"),
    ("raise OSError('libSM.so.6: cannot open shared object file')",
     "bpy does not start (OSError: libSM.so.6"),
])
def test_without_a_usable_blender_one_line_exit_2_nothing_written(tmp_path, body, words):
    fake = tmp_path / "shadow"
    fake.mkdir()
    (fake / "bpy.py").write_text(body + "\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(fake), str(ROOT)])}
    out = tmp_path / "out"
    proc = _demo(out, env=env, timeout=300)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0] and "pip install" in lines[0], lines
    assert not out.exists()
