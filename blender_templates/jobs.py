"""What the two kinds of job (a template bank, ``templates.job``; a query set,
``queries.job``) share: the options of a run and the summary it returns."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


@dataclass(kw_only=True)
class JobOptions:
    """How a job runs, whatever it renders. Keyword-only, so that each kind of job keeps its
    own positional fields first."""

    models: str = ""  # the --models text as given (resolved path for files), for the config
    recenter: bool = False
    num_shards: int = 1
    shard_index: int = 0
    resume: bool = False
    overwrite: bool = False
    progress: bool = True


@dataclass
class JobResult:
    """Summary of a finished job (what the command line prints)."""

    out: Path
    rows: int
    rendered: int
    seconds: float
    size_bytes: int
    engine: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    @property
    def rate(self) -> float:
        return self.rendered / self.seconds if self.seconds > 0 else 0.0

    def line(self) -> str:
        return (f"{self.out}: {self.rows} templates ({self.rendered} rendered now) in "
                f"{self.seconds:.1f} s, {self.rate:.2f} templates/s, "
                f"{self.size_bytes / 2**20:.1f} MiB")
