"""One writer per output: the lock file beside OUT, stale locks,
a replaced OUT.partial, an empty writer, and messages about files a live writer holds. Real
writer processes, real HDF5 files."""

import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import bankgen
import h5py
import numpy as np
import pytest

import template_bank as tb
from template_bank.lock import LockedError, lock_path
from template_bank.writer import partial_path

ROOT = Path(__file__).resolve().parents[1]
# A writer that commits 5 rows, says so, waits for a line on stdin, then writes the rest.
HOLDER = textwrap.dedent("""
    import sys
    sys.path[:0] = [{root!r}, {tests!r}]
    import bankgen, template_bank as tb
    rows = bankgen.template_rows()
    w = tb.BankWriter({out!r}, "templates", (32, 32), config={{"who": "first"}}, producer="t")
    for o in bankgen.objects():
        w.add_object(o)
    w.append(bankgen.subset(rows, slice(0, 5)))
    print("ready", flush=True)
    sys.stdin.readline()
    w.append(bankgen.subset(rows, slice(5, 10)))
    print("done", w.close(), flush=True)
""")


def start_holder(tmp_path, out, locking=True):
    script = tmp_path / "holder.py"
    script.write_text(HOLDER.format(root=str(ROOT), tests=str(ROOT / "tests"), out=str(out)))
    env = dict(os.environ, HDF5_USE_FILE_LOCKING="TRUE" if locking else "FALSE")
    proc = subprocess.Popen([sys.executable, str(script)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    assert proc.stdout.readline().strip() == "ready", proc.stderr.read()
    return proc


def finish_holder(proc):
    out, err = proc.communicate("go\n", timeout=60)
    assert proc.returncode == 0, err
    return out


def committed_rows(partial):
    with h5py.File(partial, "r", locking=False) as h5:
        return int(h5["templates"].attrs["rows_committed"]), h5["meta/config"][()]


def test_second_writer_is_refused_and_the_first_one_finishes(tmp_path, monkeypatch):
    monkeypatch.setenv("HDF5_USE_FILE_LOCKING", "FALSE")  # as on cluster file systems
    out = tmp_path / "bank.h5"
    proc = start_holder(tmp_path, out, locking=False)
    try:
        for mode in ("create", "resume"):
            with pytest.raises(LockedError) as err:
                tb.BankWriter(out, "templates", (32, 32), config={"who": "second"},
                              producer="t", mode=mode, overwrite=True)
            message = str(err.value)
            assert str(out) in message and f"pid {proc.pid}" in message, message
            assert socket.gethostname() in message and str(lock_path(out)) in message
        assert committed_rows(partial_path(out))[0] == 5  # the live .partial was not touched
        src = tb.save_bank(tmp_path / "a.h5", "templates", bankgen.objects((3,)),
                           bankgen.template_rows((3,)), config={}, producer="t")
        second = subprocess.run([sys.executable, "-m", "template_bank", "merge", str(out),
                                 str(src), "--overwrite"], capture_output=True, text=True)
        assert second.returncode == 1 and f"pid {proc.pid}" in second.stderr, second.stderr
    finally:
        finish_holder(proc)
    assert tb.validate_bank(out) == [] and not lock_path(out).exists()
    with tb.load_bank(out) as bank:
        assert len(bank) == 10 and bank.config == {"who": "first"}
        np.testing.assert_array_equal(bank.read("rgb"), bankgen.template_rows()["rgb"])


def dead_pid():
    proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True)
    return int(proc.stdout)


def write_lock(out, pid, host):
    lock_path(out).write_text(json.dumps({"pid": pid, "host": host, "what": "templates",
                                          "created_utc": "2026-01-01T00:00:00+00:00"}))


def test_stale_lock_on_this_host_is_taken_over(tmp_path, capsys):
    out = tmp_path / "bank.h5"
    w = tb.BankWriter(out, "templates", (32, 32), config={}, producer="t")
    for o in bankgen.objects():
        w.add_object(o)
    w.append(bankgen.subset(bankgen.template_rows(), slice(0, 5)))
    w.abort()
    pid = dead_pid()
    write_lock(out, pid, socket.gethostname())  # as a killed render leaves it
    w = tb.BankWriter(out, "templates", (32, 32), config={}, producer="t", mode="resume")
    assert f"taking over the lock of pid {pid}" in capsys.readouterr().err
    assert w.num_rows == 5 and json.loads(lock_path(out).read_text())["pid"] == os.getpid()
    w.append(bankgen.subset(bankgen.template_rows(), slice(5, 10)))
    w.close()
    assert not lock_path(out).exists() and tb.validate_bank(out) == []


def test_lock_of_another_host_is_refused_with_how_to_remove_it(tmp_path):
    out = tmp_path / "bank.h5"
    partial_path(out).write_bytes(b"left by the other node")
    write_lock(out, 4242, "node-17.cluster")
    for mode in ("create", "resume"):
        with pytest.raises(LockedError, match=r"pid 4242 on host node-17\.cluster") as err:
            tb.BankWriter(out, "templates", (32, 32), config={}, producer="t", mode=mode)
        assert f"rm {lock_path(out)}" in str(err.value)
    assert partial_path(out).read_bytes() == b"left by the other node"
    assert lock_path(out).exists()


def test_replaced_partial_is_not_renamed_into_place(tmp_path):
    out = tmp_path / "bank.h5"
    w = tb.BankWriter(out, "templates", (32, 32), config={}, producer="t")
    for o in bankgen.objects():
        w.add_object(o)
    w.append(bankgen.template_rows())
    lock_path(out).unlink()  # someone removed the lock by hand, and a second writer ran
    other = tb.save_bank(tmp_path / "other.h5", "templates", bankgen.objects(),
                         bankgen.template_rows(seed=1), config={}, producer="intruder")
    os.replace(other, partial_path(out))
    with pytest.raises(tb.BankError, match="was removed or replaced while this writer"):
        w.close()
    assert not out.exists()


def test_writer_closed_with_no_rows(tmp_path):
    out = tmp_path / "bank.h5"
    w = tb.BankWriter(out, "templates", (32, 32), config={}, producer="t")
    w.add_object(bankgen.objects()[0])
    with pytest.raises(tb.BankError, match=r"bank\.h5: closed with no rows written"):
        w.close()
    assert not out.exists() and not partial_path(out).exists() and not lock_path(out).exists()


def test_feature_writers_take_the_lock(tmp_path):
    out = tb.save_bank(tmp_path / "b.h5", "templates", bankgen.objects(),
                       bankgen.template_rows(), config={}, producer="t")
    kw = dict(extractor="base", checkpoint_sha256="ab" * 32, channels=4, grid=(3, 3),
              mask_rule="r")
    first = tb.FeatureWriter(out, **kw)
    with pytest.raises(LockedError, match=f"pid {os.getpid()}"):
        tb.BankWriter(out, "templates", (32, 32), config={}, producer="t", mode="append")
    first.write(0, np.zeros((10, 4, 3, 3), np.float16), np.ones((10, 3, 3), np.uint8))
    first.close()
    assert not lock_path(out).exists() and tb.validate_bank(out) == []


def test_file_held_by_a_live_writer_is_not_called_truncated(tmp_path):
    out = tmp_path / "bank.h5"
    proc = start_holder(tmp_path, out, locking=True)  # HDF5 locks the open .partial
    try:
        run = subprocess.run([sys.executable, "-m", "template_bank", "validate",
                              str(partial_path(out))], capture_output=True, text=True)
    finally:
        finish_holder(proc)
    assert run.returncode == 1
    assert f"being written by pid {proc.pid} on host {socket.gethostname()}" in run.stderr
    assert "truncated" not in run.stderr, run.stderr


def test_requeued_slurm_job_takes_over_its_earlier_runs_lock(tmp_path, monkeypatch, capsys):
    out = tmp_path / "bank.h5"
    record = {"pid": 4242, "host": "node-3", "created_utc": "2026-01-01T00:00:00+00:00",
              "slurm": {"job_id": "77", "restart": 0}}
    lock_path(out).write_text(json.dumps(record))
    monkeypatch.setenv("SLURM_JOB_ID", "78")  # another job: never guessed about
    monkeypatch.setenv("SLURM_RESTART_COUNT", "1")
    with pytest.raises(LockedError, match="node-3"):
        tb.BankWriter(out, "templates", (32, 32), config={}, producer="t", mode="resume")
    monkeypatch.setenv("SLURM_JOB_ID", "77")
    monkeypatch.setenv("SLURM_RESTART_COUNT", "0")  # the same run on two nodes: refused
    with pytest.raises(LockedError, match="node-3"):
        tb.BankWriter(out, "templates", (32, 32), config={}, producer="t", mode="resume")
    monkeypatch.setenv("SLURM_RESTART_COUNT", "1")  # requeued onto another node
    w = tb.BankWriter(out, "templates", (32, 32), config={}, producer="t", mode="resume")
    assert "an earlier run of this SLURM job" in capsys.readouterr().err
    w.abort()
    assert not lock_path(out).exists()
