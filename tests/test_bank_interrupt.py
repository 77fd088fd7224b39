"""Ctrl-C at any point of a batch commit, then resume: the finished bank must be consistent.

A render once failed its resume with "/objects row ranges cover 67 rows, the bank has 71": the
interrupt had landed after ``rows_committed`` took a batch of 4 but before ``/objects`` was
rewritten, and the resume trusted the stale table. These tests put the interrupt at that point
(and at every other line of a commit) in-process, without Blender and without timing luck.
"""

import shutil
import sys
from pathlib import Path

import bankgen
import h5py
import numpy as np
import pytest

import template_bank as tb
from template_bank.writer import BankWriter, partial_path

SIZE = 16
ROWS = bankgen.template_rows(size=SIZE)  # objects 1 and 2, 5 rows each
KEYS = list(zip(ROWS["obj_id"].tolist(), ROWS["view_id"].tolist(), strict=True))


def _writer(out, mode):
    return BankWriter(out, "templates", (SIZE, SIZE), config={"t": 1}, producer="t", mode=mode)


def _first_batch(out):
    """An interrupted render as ``--resume`` finds it: both objects declared, rows 0-1 in."""
    w = _writer(out, "create")
    for obj in bankgen.objects():
        w.add_object(obj)
    w.append(bankgen.subset(ROWS, slice(0, 2)))
    w.abort()


def _resume_and_finish(out):
    """What ``run_job`` does on --resume: skip the committed rows, write the rest in batches."""
    w = _writer(out, "resume")
    done = w.existing("obj_id", "view_id")
    done = set(zip(done["obj_id"].tolist(), done["view_id"].tolist(), strict=True))
    w.append(bankgen.subset(ROWS, [i for i, key in enumerate(KEYS) if key not in done]))
    w.close()  # validates: refuses row ranges that do not tile the rows


def _check_bank(out):
    with tb.load_bank(out) as bank:
        assert len(bank) == 10 and (bank.rows_of(1), bank.rows_of(2)) == (slice(0, 5), slice(5, 10))
        np.testing.assert_array_equal(bank.read("rgb"), ROWS["rgb"])


def _committed(out):
    with h5py.File(partial_path(out), "r") as h5:
        return int(h5["templates"].attrs["rows_committed"])


def test_interrupt_between_row_commit_and_objects_table(tmp_path, monkeypatch):
    """The interleaving of the failed render: rows_committed written, /objects not yet."""
    out = tmp_path / "bank.h5"
    _first_batch(out)
    real = BankWriter._write_objects

    def interrupted(self):
        if sys._getframe(1).f_code is BankWriter.append.__code__:
            raise KeyboardInterrupt  # as SIGINT's handler would, right after the commit
        real(self)

    w = _writer(out, "resume")
    monkeypatch.setattr(BankWriter, "_write_objects", interrupted)
    with pytest.raises(KeyboardInterrupt):
        w.append(bankgen.subset(ROWS, slice(2, 4)))
    w.abort()  # run_job's `except BaseException`
    monkeypatch.setattr(BankWriter, "_write_objects", real)
    assert _committed(out) == 4  # the batch counts; only the table is behind
    _resume_and_finish(out)
    _check_bank(out)


_WATCHED = (str(Path(tb.__file__).parent), str(Path(h5py.__file__).parent / "_hl" / "attrs.py"))


class _InterruptAtLine:
    """Trace function: ``KeyboardInterrupt`` at the ``k``-th line run in template_bank or in
    h5py's attribute code (where ``attrs[name] = v`` deletes, then recreates an attribute),
    counted from the first row write (``Dataset.resize``): before it the file is untouched."""

    def __init__(self, k):
        self.k, self.lines, self.armed = k, 0, False

    def __call__(self, frame, event, arg):
        self.armed = self.armed or frame.f_code is h5py.Dataset.resize.__code__
        if not frame.f_code.co_filename.startswith(_WATCHED):
            return None
        if event == "line" and self.armed:
            self.lines += 1
            if self.lines == self.k:
                raise KeyboardInterrupt
        return self


def _interrupted_append(out, k):
    """Append rows 2-3 with an interrupt at line ``k``; False when it finished first."""
    w = _writer(out, "resume")
    tracer = _InterruptAtLine(k)
    sys.settrace(tracer)
    try:
        w.append(bankgen.subset(ROWS, slice(2, 4)))
    except KeyboardInterrupt:
        return True
    finally:
        sys.settrace(None)
        w.abort()
    assert tracer.lines < k
    return False


@pytest.mark.filterwarnings("error")  # "interrupted bank is damaged; starting over" loses rows
def test_interrupt_at_every_line_of_a_commit_resumes_consistently(tmp_path):
    base = tmp_path / "base.h5"
    _first_batch(base)
    k = 0
    while True:
        k += 1
        out = tmp_path / str(k) / "bank.h5"
        out.parent.mkdir()
        shutil.copyfile(partial_path(base), partial_path(out))
        if not _interrupted_append(out, k):
            break
        assert _committed(out) in (2, 4), f"interrupt at line {k}"
        _resume_and_finish(out)
        _check_bank(out)
        shutil.rmtree(out.parent)
    assert k > 20  # the sweep did reach the commit


def test_deferred_records_the_signal_and_raises_when_the_block_ends():
    """Inside ``deferred`` (Blender's render and import operators) SIGINT must not raise: a
    KeyboardInterrupt inside a Cycles callback crashed Blender (exit -11 instead of 130)."""
    import os
    import signal

    from template_bank import interrupt

    reached_end_of_block = False
    with interrupt.handling():
        with pytest.raises(KeyboardInterrupt):
            with interrupt.deferred():
                os.kill(os.getpid(), signal.SIGINT)
                for _ in range(1000):  # bytecode runs: Python has run the handler by now
                    pass
                assert interrupt.requested() and interrupt.exit_code() == 130
                reached_end_of_block = True
        assert reached_end_of_block
        with pytest.raises(KeyboardInterrupt):  # outside the block it raises at once
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):
                pass
    assert not interrupt.requested()  # restored: the next command starts clean


def _ctrl_c_turned_into(error):
    """What h5py does to a Ctrl-C raised in its type-conversion callbacks (CI: the merge exited
    1 with "TypeError: Operation not defined for data type class" instead of 130)."""
    import os
    import signal

    def work(*_):
        try:
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):
                pass
        except KeyboardInterrupt:
            raise error from None
        raise AssertionError("SIGINT did not arrive")
    return work


def test_an_interrupt_that_surfaces_as_another_error_still_exits_130(capsys):
    from template_bank.command import run_command
    from template_bank.exceptions import BankError

    code = run_command("template_bank", _ctrl_c_turned_into(TypeError("h5py")),
                       failed=(BankError,))
    assert code == 130 and "interrupted" in capsys.readouterr().err
    dropped = []
    code = run_command("matcher.x", _ctrl_c_turned_into(ValueError("bad")), bad_input=(ValueError,),
                       on_interrupt=lambda: dropped.append(1) or "nothing written")
    assert code == 130 and dropped == [1]
    assert "interrupted: nothing written" in capsys.readouterr().err
    # without an interrupt the error is what it is
    assert run_command("matcher.x", lambda: (_ for _ in ()).throw(ValueError("bad")),
                       bad_input=(ValueError,)) == 2


def test_a_swallowed_interrupt_prints_no_traceback(monkeypatch):
    """SIGINT inside a weakref callback is 'Exception ignored' by Python: once recorded it is
    no error (it takes effect at check()), so the previous hook (which prints the traceback)
    does not see it; other errors still reach it, and restore() puts it back."""
    import signal as sig
    import sys
    import types

    from template_bank import interrupt as it
    seen = []
    monkeypatch.setattr(sys, "unraisablehook", lambda info: seen.append(info.exc_type))
    hook = sys.unraisablehook

    def info(exc):
        return types.SimpleNamespace(exc_type=exc, exc_value=exc(), exc_traceback=None,
                                     err_msg=None, object=None)
    with it.handling():
        sys.unraisablehook(info(KeyboardInterrupt))  # no signal recorded: an ordinary error
        it._requested = sig.SIGINT
        sys.unraisablehook(info(KeyboardInterrupt))  # recorded: swallowed
        sys.unraisablehook(info(ValueError))
    assert seen == [KeyboardInterrupt, ValueError] and sys.unraisablehook is hook
