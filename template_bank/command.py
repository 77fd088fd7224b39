"""The frame of every command line of the project: one runner and one table of exit codes.

``python -m template_bank``, the renderer (``scripts/render.py``, ``template-render``) and the
matcher's commands (``matcher.prepare``, ``recrop``, ``train``, ``index``, ``eval``,
``predict``, ``compare``, ``bop_score``) all end through :func:`run_command`:

====  ==================================================================================
code  meaning
====  ==================================================================================
0     done (``template_bank validate``: every file valid)
1     failed: a run that failed after its inputs were accepted (a Blender error, a
      non-finite loss, a full disk), or a bank that is invalid or cannot be read, or a
      request refused by the bank contract (``template_bank merge``)
2     bad input or usage: a bad command line (argparse), or one line on stderr naming the
      file, dataset row, argument or config key; nothing is written
130   interrupted by Ctrl-C (SIGINT); 143 for SIGTERM (``scancel``, a time limit): 128 + the
      signal, as shells report it. What is resumable is kept, half-written outputs go
141   stdout closed early (``template_bank info bank.h5 | head -1``), quietly
====  ==================================================================================

A message is one line on stderr, ``PROG: error: ...`` (2), ``PROG: failed: ...`` (1) or
``PROG: interrupted[: what was kept]``; an error the command did not foresee is a traceback
(Python's exit 1). docs/reliability.md lists, per command, what each code means there.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable

from . import interrupt
from .exceptions import DiskFullError

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130  # SIGINT; interrupt.exit_code() gives 143 for SIGTERM
EXIT_PIPE = 141


def run_command(prog: str, work: Callable[[], int | None], *, bad_input: tuple = (),
                failed: tuple = (), on_interrupt: Callable[[], str] | None = None) -> int:
    """Run ``work()`` (its return value, or 0 for None, is the exit code) under the recording
    interrupt handler (``template_bank.interrupt``), mapping what it raises to the table:
    ``failed`` (and ``DiskFullError``) to 1, ``bad_input`` to 2, an interrupt to 128 + the
    signal after ``on_interrupt()`` (a sentence: what was kept or removed). Parse the command
    line before: argparse's own usage errors exit 2 before any handler is installed."""
    with interrupt.handling():  # inside: requested() is reset when the block ends
        try:
            rc = work()
            sys.stdout.flush()  # a closed pipe shows here, not as noise at interpreter exit
            interrupt.check()  # a Ctrl-C swallowed by a callback still ends the command
        except KeyboardInterrupt:
            return _interrupted(prog, on_interrupt)
        except BrokenPipeError:
            _silence_stdout()
            return EXIT_PIPE
        except Exception as err:
            if interrupt.requested():  # the Ctrl-C surfaced as another error (h5py turns
                return _interrupted(prog, on_interrupt)  # one in its callbacks into TypeError)
            if isinstance(err, (*failed, DiskFullError)):  # first: a DiskFullError is a BankError
                print(f"{prog}: failed: {err}", file=sys.stderr)
                return EXIT_FAILED
            if isinstance(err, bad_input):
                print(f"{prog}: error: {err}", file=sys.stderr)
                return EXIT_USAGE
            raise
    return EXIT_OK if rc is None else rc


def _interrupted(prog: str, on_interrupt) -> int:
    code = interrupt.exit_code()  # read before the note: it may take a while
    note = on_interrupt() if on_interrupt else ""
    print(f"{prog}: interrupted{': ' + note if note else ''}", file=sys.stderr)
    return code


def _silence_stdout() -> None:
    """The reader went away (``| head``): point stdout at /dev/null so that the final flush
    does not print a second traceback."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)
