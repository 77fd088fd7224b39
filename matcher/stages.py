"""Jobs made of stages, each a command a user can run alone: printed as it starts, skipped when
its output exists (so an interrupted job resumes where it stopped), timed into a log.

    from matcher.stages import Stages
    jobs = Stages(root, log_file=out / "job_log.json")  # commands run in ``root``
    jobs.run("templates", [sys.executable, "scripts/render.py", ...], done=Path("t.h5"))
    jobs.log                                # [{"stage", "command", "seconds", "skipped"?}]

With ``log_file`` the log is written after every stage, and a stage skipped because an earlier
run did it keeps the seconds that run measured, so ``seconds`` is the job's whole work however
often it was interrupted.

A stage that fails ends the job with its exit status and the line to resume it; the output a
failed stage left is the stage's own concern (every command of the project writes atomically).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path


class StageFailed(SystemExit):
    """A stage's command exited non-zero: ends the job with a one-line message."""


class Stages:
    def __init__(self, root: Path, job: str | None = None, log_file: Path | None = None):
        self.root, self.log, self.log_file = Path(root), [], log_file
        self.job = job or Path(sys.argv[0]).name
        self.before: dict[str, float] = {}
        if log_file is not None and Path(log_file).is_file():
            try:
                old = json.loads(Path(log_file).read_text())["stages"]
                self.before = {s["stage"]: float(s["seconds"]) for s in old}
            except (ValueError, KeyError, TypeError):
                self.before = {}  # an unreadable log: the times start again

    @property
    def seconds(self) -> float:
        """The stages' work in seconds, measured now or by the run that did them."""
        return float(sum(s["seconds"] for s in self.log))

    def _save(self) -> None:
        if self.log_file is not None:
            tmp = Path(f"{self.log_file}.tmp")
            tmp.write_text(json.dumps({"stages": self.log, "seconds": self.seconds},
                                      indent=1) + "\n")
            os.replace(tmp, self.log_file)

    def shown(self, cmd) -> str:
        return " ".join(str(c) for c in cmd).replace(sys.executable, "python")

    def run(self, title: str, cmd: list, done: Path) -> float:
        """Run ``cmd`` unless ``done`` exists; returns the seconds it took now (0 when
        skipped)."""
        shown = self.shown(cmd)
        if Path(done).exists():
            print(f"\n== {title}: done already ({done})", flush=True)
            self.log.append({"stage": title, "command": shown, "skipped": True,
                             "seconds": self.before.get(title, 0.0)})
            self._save()
            return 0.0
        print(f"\n== {title}\n$ {shown}", flush=True)
        t0 = time.perf_counter()
        rc = subprocess.call([str(c) for c in cmd], cwd=self.root)
        if rc != 0:
            raise StageFailed(f"{self.job}: stage '{title}' failed (exit {rc}); rerun "
                              f"{self.job} to resume")
        seconds = round(time.perf_counter() - t0, 1)
        self.log.append({"stage": title, "command": shown, "seconds": seconds})
        self._save()
        return seconds
