"""Jobs made of stages, each a command a user can run alone: printed as it starts, skipped when
its output exists (so an interrupted job resumes where it stopped), timed into a log.

    from matcher.stages import Stages
    jobs = Stages(root)                     # commands run with ``root`` as working directory
    jobs.run("templates", [sys.executable, "scripts/render.py", ...], done=Path("t.h5"))
    jobs.log                                # [{"stage", "command", "seconds", "skipped"?}]

A stage that fails ends the job with its exit status and the line to resume it; the output a
failed stage left is the stage's own concern (every command of the project writes atomically).
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path


class StageFailed(SystemExit):
    """A stage's command exited non-zero: ends the job with a one-line message."""


class Stages:
    def __init__(self, root: Path, job: str | None = None):
        self.root, self.log = Path(root), []
        self.job = job or Path(sys.argv[0]).name

    def shown(self, cmd) -> str:
        return " ".join(str(c) for c in cmd).replace(sys.executable, "python")

    def run(self, title: str, cmd: list, done: Path) -> float:
        """Run ``cmd`` unless ``done`` exists; returns the seconds it took (0 when skipped)."""
        shown = self.shown(cmd)
        if Path(done).exists():
            print(f"\n== {title}: done already ({done})", flush=True)
            self.log.append({"stage": title, "command": shown, "seconds": 0.0, "skipped": True})
            return 0.0
        print(f"\n== {title}\n$ {shown}", flush=True)
        t0 = time.perf_counter()
        rc = subprocess.call([str(c) for c in cmd], cwd=self.root)
        if rc != 0:
            raise StageFailed(f"{self.job}: stage '{title}' failed (exit {rc}); rerun "
                              f"{self.job} to resume")
        seconds = round(time.perf_counter() - t0, 1)
        self.log.append({"stage": title, "command": shown, "seconds": seconds})
        return seconds
