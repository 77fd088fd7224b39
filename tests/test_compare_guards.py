"""matcher.compare replaces an existing --out (or chart) only with --overwrite, and never one of
its inputs (a report, the --append-to file); refused before anything is written."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from matcher.evaluation.cli import compare_main


def _metrics(path: Path, method: str) -> Path:
    variant = {"acc15": 0.5, "recognition": {"overall": 0.9}, "mean_pose_error_deg": 12.0}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"method": method, "sets": {"q": {"variants": {"v": variant}}}}))
    return path


def _snapshot(folder: Path) -> dict:
    return {p: p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_existing_out_is_replaced_only_with_overwrite(tmp_path, capsys):
    a, b = _metrics(tmp_path / "L" / "metrics.json", "a"), _metrics(tmp_path / "G" / "m.json", "b")
    bank = tmp_path / "bank.h5"
    bank.write_bytes(b"\x89HDF\r\n\x1a\n not markdown")
    before = _snapshot(tmp_path)
    assert compare_main([str(a), str(b), "--out", str(bank)]) == 2
    err = capsys.readouterr().err
    assert f"--out {bank}: exists; pass --overwrite" in err and err.count("\n") == 1
    assert _snapshot(tmp_path) == before  # no chart either: refused before anything
    assert compare_main([str(a), str(b), "--out", str(bank), "--overwrite"]) == 0
    assert bank.read_text().startswith("## Local vs global")


def test_second_compare_to_the_same_default_out_needs_overwrite(tmp_path, capsys):
    a, b = _metrics(tmp_path / "L" / "metrics.json", "a"), _metrics(tmp_path / "G" / "m.json", "b")
    assert compare_main([str(a), str(b)]) == 0
    capsys.readouterr()
    before = _snapshot(tmp_path)
    assert compare_main([str(a), str(b)]) == 2
    assert str(tmp_path / "L" / "comparison.md") in capsys.readouterr().err
    assert _snapshot(tmp_path) == before
    assert compare_main([str(a), str(b), "--overwrite"]) == 0


@pytest.mark.parametrize("which", ["report", "append_to"])
def test_out_that_is_an_input_is_refused_also_with_overwrite(tmp_path, capsys, which):
    a, b = _metrics(tmp_path / "L" / "metrics.json", "a"), _metrics(tmp_path / "G" / "m.json", "b")
    md = tmp_path / "L" / "report.md"
    md.write_text("# my report\n")
    victim = b if which == "report" else md
    before = _snapshot(tmp_path)
    assert compare_main([str(a), str(b), "--append-to", str(md), "--out", str(victim),
                         "--overwrite"]) == 2
    assert f"--out {victim} is an input of" in capsys.readouterr().err
    assert _snapshot(tmp_path) == before
