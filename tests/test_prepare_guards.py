"""matcher.prepare refuses, before writing, an --out that is one of its inputs (models_info.json,
a scene's ground truth or frame, the --targets or --definition file), also with --overwrite:
the input keeps its bytes and no OUT.partial is left."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from test_prepare_bop import make_bop

from matcher.data.cli import main


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    return make_bop(tmp_path_factory.mktemp("bop") / "mydata")


@pytest.fixture
def bop(source, tmp_path) -> Path:
    """A private copy: a refusal that failed would damage only this test's dataset."""
    return Path(shutil.copytree(source, tmp_path / "mydata"))


def _run(capsys, *args) -> tuple[int, str]:
    code = main([str(a) for a in args] + ["--quiet"])
    out = capsys.readouterr()
    return code, out.out + out.err


def _files(folder: Path) -> dict:
    return {p: p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _extra_files(bop: Path, which: str) -> tuple[list, Path]:
    """(extra arguments, the input file used as --out) of one case."""
    if which == "targets":
        targets = bop / "targets.json"
        targets.write_text(json.dumps([{"im_id": 1, "obj_id": 1, "inst_count": 1,
                                        "scene_id": 1}]))
        return ["--targets", targets], targets
    if which == "definition":
        defn = bop / "plain.json"
        defn.write_text(json.dumps({"name": "plain", "objects": [{"obj_id": 1}, {"obj_id": 2}],
                                    "crop": {"method": "virtual_box"}}))
        return ["--definition", defn], defn
    return [], {"models_info": bop / "models" / "models_info.json",
                "scene_gt": bop / "test" / "000001" / "scene_gt.json",
                "frame": bop / "test" / "000001" / "rgb" / "000000.png",
                "mask": bop / "test" / "000002" / "mask_visib" / "000003_000000.png"}[which]


@pytest.mark.parametrize("which", ["models_info", "scene_gt", "frame", "mask", "targets",
                                   "definition"])
def test_out_that_is_an_input_is_refused_also_with_overwrite(bop, capsys, which):
    extra, victim = _extra_files(bop, which)
    dataset = [] if which == "definition" else ["--dataset", "bop"]
    before = _files(bop)
    code, text = _run(capsys, *dataset, "--root", bop, "--size", "64", *extra, "--overwrite",
                      "--out", victim)
    assert code == 2, text
    assert f"--out {victim} is an input of" in text and "nothing was changed" in text, text
    assert text.count("\n") == 1
    assert _files(bop) == before  # every input byte-identical, no OUT.partial beside it


def test_out_through_a_symlink_to_an_input_is_refused(bop, tmp_path, capsys):
    link = tmp_path / "q.h5"
    link.symlink_to(bop / "models" / "models_info.json")
    before = _files(bop)
    code, text = _run(capsys, "--dataset", "bop", "--root", bop, "--size", "64", "--overwrite",
                      "--out", link)
    assert code == 2 and f"--out {link} is an input of models_info.json" in text, text
    assert _files(bop) == before and link.is_symlink()


def test_zero_symmetry_axis_in_models_info_is_refused(bop, tmp_path, capsys):
    info = bop / "models" / "models_info.json"
    data = json.loads(info.read_text())
    data["2"]["symmetries_continuous"] = [{"axis": [0, 0, 0], "offset": [0, 0, 0]}]
    info.write_text(json.dumps(data))
    before = _files(bop)
    out = tmp_path / "q.h5"
    code, text = _run(capsys, "--dataset", "bop", "--root", bop, "--size", "64", "--out", out)
    assert code == 2 and text.count("\n") == 1, text
    assert f"{info}: object 2: symmetries_continuous[0]: axis [0, 0, 0] is not a finite, " \
        f"non-zero 3-vector" in text
    assert _files(bop) == before and not list(tmp_path.glob("q.h5*"))
