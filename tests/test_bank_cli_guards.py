"""The command lines of merge and recrop speak in their own flags (not the Python API's
overwrite=True / mode='resume'), refuse an output that exists or is an input, and a bad --size,
before the output is touched: no OUT.partial, the existing file's bytes unchanged."""

from __future__ import annotations

import pytest
from test_merge import shard

pytest.importorskip("tqdm")

import trainbanks  # noqa: E402

from matcher.data.cli import recrop_main  # noqa: E402
from template_bank.cli import main as bank_main  # noqa: E402


def _left(path) -> list:
    return sorted(p.name for p in path.parent.glob(path.name + ".*"))


def test_merge_to_an_existing_out_names_the_flag(tmp_path, capsys):
    a, b = shard(tmp_path, "a.h5", slice(0, 5)), shard(tmp_path, "b.h5", slice(5, 10))
    out = tmp_path / "m.h5"
    out.write_bytes(b"someone's file")
    assert bank_main(["merge", str(out), str(a), str(b)]) == 1
    err = capsys.readouterr().err
    assert f"merge: {out}: exists; pass --overwrite to replace it" in err, err
    assert "overwrite=True" not in err and "mode=" not in err
    assert out.read_bytes() == b"someone's file" and _left(out) == []
    assert bank_main(["merge", "--overwrite", str(a), str(a), str(b)]) == 1
    assert f"merge: output {a} is an input of source" in capsys.readouterr().err
    assert bank_main(["merge", "--overwrite", str(out), str(a), str(b)]) == 0


@pytest.fixture
def src(tmp_path):
    return trainbanks.write(tmp_path / "t.h5", (1,), 32, level=1)


@pytest.mark.parametrize("size", ["0", "-3", "4"])
def test_recrop_bad_size_is_refused_naming_it_and_leaves_nothing(src, tmp_path, capsys, size):
    dst = tmp_path / "c.h5"
    assert recrop_main([str(src), str(dst), "--size", size, "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"--size {size}: must be at least 8 px" in err and "chunk" not in err, err
    assert not dst.exists() and _left(dst) == []


def test_recrop_existing_output_or_its_own_input_is_refused(src, tmp_path, capsys):
    dst = tmp_path / "c.h5"
    dst.write_bytes(b"keep")
    before = src.read_bytes()
    assert recrop_main([str(src), str(dst), "--size", "16", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"{dst}: exists; pass --overwrite to replace it" in err and "overwrite=True" not in err
    assert dst.read_bytes() == b"keep" and _left(dst) == []
    assert recrop_main([str(src), str(src), "--size", "16", "--overwrite", "--quiet"]) == 2
    assert f"output {src} is an input of the source bank" in capsys.readouterr().err
    assert src.read_bytes() == before and _left(src) == []
    assert recrop_main([str(src), str(dst), "--size", "16", "--overwrite", "--quiet"]) == 0


def test_a_failed_recrop_leaves_no_partial(src, tmp_path, capsys, monkeypatch):
    from matcher.data import recrop

    def broken(*a, **k):
        raise ValueError("a block failed")

    monkeypatch.setattr(recrop, "recrop_rows", broken)
    dst = tmp_path / "c.h5"
    assert recrop_main([str(src), str(dst), "--size", "16", "--quiet"]) == 2
    assert "a block failed" in capsys.readouterr().err
    assert not dst.exists() and _left(dst) == []
