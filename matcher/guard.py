"""Output guards shared by the matcher commands (train, eval, predict, compare).

The commands end through the project's one runner and exit-code table,
``template_bank.command.run_command`` (0 done, 1 failed, 2 bad input or usage, 130 / 143
interrupted); :func:`run_report_cli` is that runner for a command that writes a report folder.

Output guards: a command never deletes what it did not write. ``matcher.eval`` marks every
report folder with ``eval_report.json`` (the list of files it wrote) and replaces, with
``--overwrite``, only a folder that holds nothing else; ``matcher.train`` refuses a run
directory that holds a checkpoint unless ``--resume`` or ``--overwrite``.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

from template_bank import interrupt
from template_bank.command import EXIT_FAILED, EXIT_OK, EXIT_USAGE, run_command
from template_bank.exceptions import BankError
from template_bank.inputs import unwritable
from template_bank.lock import WriterLock

REPORT_MARKER = "eval_report.json"
RUN_FILES = ("model.safetensors", "state.pt", "config.json", "checkpoint.json")
METRICS = "metrics.jsonl"


class OutputError(ValueError):
    """An output path the command must not write to (exit 2)."""


def device_arg(text: str):
    """argparse type of ``--device`` (eval, index, predict): a bad name or a CUDA device on a
    machine without one is a usage error (exit 2) at parse time, not a traceback after the
    inputs were read."""
    import argparse

    import torch

    try:
        device = torch.device(text)
    except (RuntimeError, ValueError):
        raise argparse.ArgumentTypeError(f"{text!r} is not a device (cpu, cuda, cuda:N)") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise argparse.ArgumentTypeError(f"{text}: no CUDA device is available on this machine; "
                                         f"use --device cpu")
    if device.type == "cuda" and (device.index or 0) >= torch.cuda.device_count():
        raise argparse.ArgumentTypeError(f"{text}: this machine has "
                                         f"{torch.cuda.device_count()} CUDA device(s)")
    return text


def run_report_cli(prog: str, out: Path, work, bad_input: tuple) -> int:
    """``run_command`` for a command that writes a report folder through ``OUT.partial``
    (matcher.eval, matcher.predict; ``prog`` is also its marker's tool name): on any failure or
    interrupt its own partial folder goes, so nothing half-written stays."""
    def interrupted():
        drop_partial(out, prog)
        return f"nothing written to {out}"

    try:
        created, lock = _lock_report(out, prog)
    except BankError as err:  # another run writes this --out, or its folder is not writable
        print(f"{prog}: error: --out {err}", file=sys.stderr)
        return EXIT_USAGE
    rc = EXIT_FAILED
    try:  # an unforeseen error (a traceback) must not leave the partial folder either
        rc = run_command(prog, work, bad_input=bad_input, on_interrupt=interrupted)
    finally:
        if rc != EXIT_OK:
            drop_partial(out, prog)
        lock.release()
        _remove_if_empty(created)
    return rc


def _lock_report(out: Path, prog: str) -> tuple[list[Path], WriterLock]:
    """One run per ``--out`` (``OUT.lock``, as render's): a second eval to the same folder used
    to delete the first one's live ``OUT.partial``. Taken before any input is read, so the
    second run is refused at once, not after its compute. Missing parent folders are created
    for the lock file (the list comes back, to be removed again if they stay empty)."""
    created = [p for p in reversed(out.absolute().parents) if not p.exists()]
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        return created, WriterLock(out, f"{prog}: writing the report").acquire()
    except OSError as err:
        _remove_if_empty(created)
        raise BankError(f"{out}: cannot create its folder {out.parent} "
                        f"({err.strerror or err})") from err
    except BankError:
        _remove_if_empty(created)
        raise


def _remove_if_empty(folders: list[Path]) -> None:
    for folder in reversed(folders):  # deepest first
        try:
            folder.rmdir()
        except OSError:
            return  # not empty (the report is in it), or gone


# ------------------------------------------------------------------ matcher.eval reports
def _files(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if not p.is_dir())


def _marker(folder: Path, tool: str = "matcher.eval") -> dict | None:
    try:
        data = json.loads((folder / REPORT_MARKER).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and data.get("tool") == tool else None


def check_report_out(out: Path, overwrite: bool, tool: str = "matcher.eval") -> None:
    """Refuse, before any compute, an ``--out`` that ``tool`` (matcher.eval, matcher.predict)
    would have to delete foreign data in.

    Accepted: a missing path, an empty folder, or (with ``--overwrite``) a previous report that
    holds only the files its marker lists. A file, a folder of other data, or a report with
    files added since (``matcher.compare`` output, notes) is refused, also with --overwrite.
    """
    if out.is_symlink():  # the finished report replaces the folder by a rename
        raise OutputError(f"--out {out}: is a symbolic link (to {out.readlink()}); give the "
                          f"folder itself")
    if out.exists() and not out.is_dir():
        raise OutputError(f"--out {out}: is a file, not a report folder")
    _check_partial(partial_dir(out), tool)
    if not out.is_dir() or not any(out.iterdir()):
        return
    marker = _marker(out, tool)
    if marker is None:
        raise OutputError(f"--out {out}: a non-empty folder that is not a report of {tool}"
                          f" (no {REPORT_MARKER}); refused, also with --overwrite: choose a "
                          f"new folder")
    if not overwrite:
        raise OutputError(f"--out {out}: holds a previous report; pass --overwrite to replace "
                          f"it")
    own = set(marker.get("files", [])) | {REPORT_MARKER}
    foreign = [f for f in _files(out) if f not in own]
    if foreign:
        raise OutputError(f"--out {out}: {out / foreign[0]} was not written by {tool} "
                          f"({len(foreign)} such file(s)); move them away to replace the report")


def _check_partial(tmp: Path, tool: str = "matcher.eval") -> None:
    """``OUT.partial`` may be removed only when it is the tool's own (marked) or empty."""
    if tmp.exists() and (not tmp.is_dir() or (any(tmp.iterdir()) and _marker(tmp, tool) is None)):
        raise OutputError(f"{tmp}: exists and was not written by {tool}; remove it")


def partial_dir(out: Path) -> Path:
    return out.with_name(out.name + ".partial")


def start_report(out: Path, tool: str = "matcher.eval") -> Path:
    """A fresh ``OUT.partial`` folder, marked as the tool's so that a later run may clear it."""
    tmp = partial_dir(out)
    if tmp.exists():
        _check_partial(tmp, tool)
        shutil.rmtree(tmp)  # a crashed run's leftover (marked as eval's)
    tmp.mkdir(parents=True)
    (tmp / REPORT_MARKER).write_text(json.dumps({"tool": tool, "complete": False}))
    return tmp


def finish_report(tmp: Path, out: Path, overwrite: bool, tool: str = "matcher.eval") -> Path:
    """List the report's files in its marker (written last), then rename it to ``out``."""
    interrupt.check()  # a swallowed Ctrl-C: the report is not put in place
    files = [f for f in _files(tmp) if f != REPORT_MARKER]
    (tmp / REPORT_MARKER).write_text(json.dumps(
        {"tool": tool, "complete": True, "files": files}, indent=1) + "\n")
    check_report_out(out, overwrite, tool)  # again: files may have appeared during the run
    if out.is_dir():
        shutil.rmtree(out)  # empty, or only the previous report's own files (checked above)
    tmp.rename(out)
    return out


def add_to_report(folder: Path, paths) -> None:
    """Record files another matcher tool derived into a report (``matcher.compare``): they are
    regenerable, so a later ``matcher.eval --overwrite`` may replace them."""
    marker = _marker(folder)
    if marker is None or not marker.get("complete"):
        return
    names = {str(Path(p).resolve().relative_to(folder.resolve())) for p in paths}
    marker["files"] = sorted(set(marker.get("files", [])) | names)
    (folder / REPORT_MARKER).write_text(json.dumps(marker, indent=1) + "\n")


def drop_partial(out: Path, tool: str = "matcher.eval") -> None:
    """Remove eval's own ``OUT.partial`` (after an interrupt or a failure): marked, or holding
    nothing but the marker being written (a Ctrl-C between ``start_report``'s mkdir and its
    marker write left an unmarked folder behind)."""
    tmp = partial_dir(out)
    if tmp.is_dir() and (_marker(tmp, tool) is not None or set(_files(tmp)) <= {REPORT_MARKER}):
        shutil.rmtree(tmp, ignore_errors=True)


# ------------------------------------------------------------------ matcher.train runs
def check_run_out(out: Path, resume: bool, overwrite: bool) -> None:
    """Refuse to start a new run over a trained one unless ``--overwrite`` (then its files go);
    a ``metrics.jsonl`` without a checkpoint is replaced only with ``--overwrite``, and only
    when train wrote it (a person's log of the same name is never replaced)."""
    if out.exists() and not out.is_dir():
        raise OutputError(f"--out {out}: is a file, not a run directory")
    if resume and overwrite:
        raise OutputError("--resume and --overwrite exclude each other")
    if (folder := unwritable(out / RUN_FILES[0])) is not None:
        raise OutputError(f"--out {out}: the folder {folder} is not writable")
    held = [n for n in RUN_FILES if (out / n).exists()]
    if resume:
        return
    if not held:
        _check_lone_log(out / METRICS, overwrite)
        return
    if not overwrite:
        raise OutputError(f"--out {out}: holds a training run ({', '.join(held)}); pass "
                          f"--resume to continue it or --overwrite to replace it")


def _check_lone_log(log: Path, overwrite: bool) -> None:
    if not log.exists():
        return
    if not _written_by_train(log):
        raise OutputError(f"--out {log.parent}: holds {log}, which matcher.train did not write "
                          f"(its first line is not train's data record); refused, also with "
                          f"--overwrite: choose a new folder or move the file away")
    if not overwrite:
        raise OutputError(f"--out {log.parent}: holds {log} of a run that saved no checkpoint; "
                          f"pass --overwrite to replace it")


def _written_by_train(log: Path) -> bool:
    """train's log opens with its data summary, ``{"kind": "data", ...}``."""
    try:
        with open(log) as handle:
            first = json.loads(handle.readline())
    except (OSError, ValueError):
        return False
    return isinstance(first, dict) and first.get("kind") == "data"


def clear_run(out: Path) -> None:
    """--overwrite: remove the previous run's own files (nothing else in the folder)."""
    for name in (*RUN_FILES, METRICS):
        (out / name).unlink(missing_ok=True)
    for name in ("tb", "best"):  # tensorboard events, the best-epoch checkpoint: train's own
        shutil.rmtree(out / name, ignore_errors=True)
