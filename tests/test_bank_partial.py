"""What a producer may do with an interrupted OUT.partial (template_bank.partial), the writer's
abort that discards an empty one, the command-line frame and dropping /features."""

import bankgen
import h5py
import numpy as np
import pytest

import template_bank as tb
from template_bank import interrupt
from template_bank.command import run_command
from template_bank.features import drop_features
from template_bank.partial import committed_rows, partial_path, settle


def _writer(out):
    w = tb.BankWriter(out, "templates", (32, 32), config={"who": "test"}, producer="t")
    for o in bankgen.objects():
        w.add_object(o)
    return w


def test_settle_keeps_committed_rows_and_removes_an_empty_partial(tmp_path):
    out = tmp_path / "b.h5"
    assert settle(out) == "nothing was written"
    w = _writer(out)
    w.abort()
    assert committed_rows(partial_path(out)) == 0
    assert "no rows were committed" in settle(out) and not partial_path(out).exists()
    w = _writer(out)
    w.append(bankgen.subset(bankgen.template_rows(), slice(0, 3)))
    w.abort()
    assert committed_rows(partial_path(out)) == 3
    assert "3 rows committed" in settle(out) and partial_path(out).exists()


def test_settle_leaves_an_unreadable_partial_and_a_live_writers_one(tmp_path):
    out = tmp_path / "b.h5"
    partial_path(out).write_bytes(b"not hdf5")
    assert committed_rows(partial_path(out)) is None
    assert "unreadable" in settle(out) and partial_path(out).exists()
    partial_path(out).unlink()
    w = _writer(out)
    try:
        assert "another writer" in settle(out) and partial_path(out).exists()
    finally:
        w.abort()


def test_abort_discards_only_an_empty_partial(tmp_path):
    out = tmp_path / "b.h5"
    _writer(out).abort(discard_empty=True)
    assert not partial_path(out).exists()
    w = _writer(out)
    w.append(bankgen.subset(bankgen.template_rows(), slice(0, 2)))
    w.abort(discard_empty=True)
    assert committed_rows(partial_path(out)) == 2


def test_run_command_runs_under_the_recording_handler():
    from template_bank.command import EXIT_FAILED, EXIT_OK, EXIT_USAGE

    assert run_command("x", lambda: 42) == 42
    assert run_command("x", lambda: None) == EXIT_OK
    assert run_command("x", lambda: interrupt.check() or int(interrupt.requested())) == 0
    assert run_command("x", _raise(ValueError("bad")), bad_input=(ValueError,)) == EXIT_USAGE
    assert run_command("x", _raise(RuntimeError("boom")), failed=(RuntimeError,)) == EXIT_FAILED
    with pytest.raises(KeyError):  # an error the command did not foresee: a traceback
        run_command("x", _raise(KeyError("k")), bad_input=(ValueError,))


def _raise(err):
    def work():
        raise err
    return work


def test_drop_features_keeps_everything_else(tmp_path):
    out = tmp_path / "b.h5"
    w = _writer(out)
    w.append(bankgen.template_rows())
    w.close()
    with h5py.File(out, "r+") as h5:
        h5.create_group("features").create_dataset("maps", data=np.zeros((1, 2)))
    with tb.Bank(out) as bank:
        before = bank.read("rgb")
    drop_features(out)
    with h5py.File(out, "r") as h5:
        assert "features" not in h5
    with tb.Bank(out) as bank:
        assert np.array_equal(bank.read("rgb"), before)
