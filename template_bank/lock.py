"""One writer per output: an exclusive lock file ``OUT.lock`` beside the bank.

Why not rely on HDF5's own file locking: clusters often turn it off
(``HDF5_USE_FILE_LOCKING=FALSE``), and it protects an open file, not a path. A second render to
the same ``--out`` used to unlink the first one's live ``OUT.partial`` and create its own; the
first then validated and renamed the *second* one's file and reported its own row count. The lock
file names its owner (pid, host), is created atomically (a hard link of a finished temporary
file, or ``O_CREAT | O_EXCL`` where links are not supported), and is removed when the writer
closes or aborts. A lock whose owner is gone (same host, pid not alive; or an earlier run of
the same requeued SLURM job, by ``SLURM_JOB_ID`` and ``SLURM_RESTART_COUNT``) is taken over with
a message; a lock of another host is never guessed about: the message says how to remove it.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import weakref
from datetime import UTC, datetime
from pathlib import Path

from .exceptions import BankError

_HELD: set[str] = set()  # lock files held by live writers of this process


class LockedError(BankError):
    """Another writer (alive, or on another host) holds the output's lock file."""


def lock_path(out: str | os.PathLike) -> Path:
    """``OUT.lock`` of an output ``OUT`` (also of its ``OUT.partial``)."""
    text = os.fspath(out)
    if text.endswith(".partial"):
        text = text[: -len(".partial")]
    return Path(f"{text}.lock")


def read_owner(path: Path) -> dict | None:
    """The lock file's owner record, {} when unreadable, None when there is no lock file."""
    try:
        return dict(json.loads(path.read_text()))
    except FileNotFoundError:
        return None
    except (OSError, ValueError, TypeError):
        return {}


def describe(owner: dict) -> str:
    if not owner:
        return "an unknown writer (the lock file is empty or unreadable)"
    return (f"pid {owner.get('pid')} on host {owner.get('host')} (since "
            f"{owner.get('created_utc')}: {owner.get('what', '?')})")


def owner_alive(owner: dict) -> bool | None:
    """True / False for an owner on this host; None when it cannot be told (other host)."""
    if not owner or owner.get("host") != socket.gethostname():
        return None
    pid = int(owner.get("pid", -1))
    if pid == os.getpid():
        return True  # held in this process; _HELD tells a live writer from a leaked file
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # exists, owned by another user
    except (OSError, ValueError, OverflowError):
        return False
    return True


def live_writer(out: str | os.PathLike) -> str | None:
    """'pid N on host H ...' when a writer that is alive (or may be) holds ``out``'s lock."""
    path = lock_path(out)
    owner = read_owner(path)
    if owner is None or _is_stale(path, owner):
        return None
    return describe(owner)


def _slurm_run() -> dict | None:
    """This process's SLURM job and restart count (a requeued job keeps its id)."""
    job = os.environ.get("SLURM_JOB_ID")
    if not job:
        return None
    return {"job_id": job, "restart": int(os.environ.get("SLURM_RESTART_COUNT", "0") or 0)}


def _earlier_run_of_this_job(owner: dict) -> bool:
    """The owner was an earlier run of this same SLURM job (it was requeued, possibly onto
    another node): SLURM ends a run before it requeues it, so that owner is gone."""
    mine, theirs = _slurm_run(), owner.get("slurm")
    return bool(mine and isinstance(theirs, dict) and theirs.get("job_id") == mine["job_id"]
                and int(theirs.get("restart", 0)) < mine["restart"])


def _is_stale(path: Path, owner: dict) -> bool:
    if owner and owner.get("host") == socket.gethostname() and owner.get("pid") == os.getpid():
        return str(path) not in _HELD  # our own pid, but no live writer: left by a leak
    return owner_alive(owner) is False or _earlier_run_of_this_job(owner)


def _release(path: str) -> None:
    """Remove the lock file if it is still this process's (not one taken over since)."""
    _HELD.discard(path)
    owner = read_owner(Path(path))
    if owner and owner.get("pid") == os.getpid() and owner.get("host") == socket.gethostname():
        Path(path).unlink(missing_ok=True)


class WriterLock:
    """Exclusive lock of one output path; ``acquire()`` raises ``LockedError`` when taken."""

    def __init__(self, out: str | os.PathLike, what: str = "writing"):
        self.out = Path(out)
        self.path = lock_path(out)
        self.what = what
        self.held = False

    def acquire(self) -> WriterLock:
        for _ in range(3):  # a stale lock is moved away, then the creation is retried
            if self._create():
                self.held = True
                _HELD.add(str(self.path))
                # A writer dropped without close()/abort() gives its lock back when collected.
                self._finalizer = weakref.finalize(self, _release, str(self.path))
                return self
            owner = read_owner(self.path)
            if owner is None:
                continue  # released in between
            if not _is_stale(self.path, owner):
                raise LockedError(self._refusal(owner))
            self._take_over(owner)
        raise LockedError(f"{self.out}: could not take the lock file {self.path} (writers "
                          f"racing for it?)")

    def release(self) -> None:
        if self.held:
            self.held = False
            self._finalizer()

    def _record(self) -> str:
        return json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "what": self.what,
                           "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
                           "argv": sys.argv[:8], "slurm": _slurm_run()})

    def _create(self) -> bool:
        """Create the lock file atomically, with its content; False when it exists."""
        tmp = self.path.with_name(f"{self.path.name}.{socket.gethostname()}.{os.getpid()}")
        try:
            tmp.write_text(self._record())
        except OSError as err:
            raise BankError(f"{self.out}: cannot create the lock file {self.path} "
                            f"({err.strerror or err}); its folder must be writable") from err
        try:
            os.link(tmp, self.path)  # atomic, and the lock is never seen without its owner
            return True
        except FileExistsError:
            return False
        except OSError:  # no hard links on this file system
            return self._create_exclusive()
        finally:
            tmp.unlink(missing_ok=True)

    def _create_exclusive(self) -> bool:
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "w") as handle:
            handle.write(self._record())
        return True

    def _take_over(self, owner: dict) -> None:
        """Remove a stale lock, unless another writer replaced it meanwhile."""
        moved = self.path.with_name(f"{self.path.name}.stale.{os.getpid()}")
        try:
            os.rename(self.path, moved)  # only one of several racing writers gets this file
        except FileNotFoundError:
            return
        if read_owner(moved) != owner:  # we moved a fresh lock: put it back, refuse
            try:
                os.link(moved, self.path)
            except OSError:
                pass
            moved.unlink(missing_ok=True)
            raise LockedError(self._refusal(read_owner(self.path) or {}))
        moved.unlink(missing_ok=True)
        why = "an earlier run of this SLURM job" if _earlier_run_of_this_job(owner) else \
            "no longer running"
        print(f"warning: {self.path}: taking over the lock of {describe(owner)}, {why} (its "
              f"{self.out.name}.partial is resumed or replaced)", file=sys.stderr)

    def _refusal(self, owner: dict) -> str:
        alive = owner_alive(owner)
        if alive is None and owner:
            how = (f"if no writer runs there any more, remove the lock file: rm {self.path}")
        elif alive is None:
            how = f"if no writer is running, remove the lock file: rm {self.path}"
        else:
            how = "wait for it to finish, or stop it first"
        return (f"{self.out}: is being written by {describe(owner)} (lock file {self.path}); "
                f"{how}")
