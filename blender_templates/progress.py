"""Progress display: tqdm when installed (templates/s and ETA), else a line every 10 s."""

from __future__ import annotations

import sys
import time


class Progress:
    """Counts templates; ``initial`` of ``total`` were already done (resume)."""

    def __init__(self, total: int, initial: int = 0, enabled: bool = True):
        self.total, self.done, self.enabled = total, initial, enabled
        self._bar = None
        self._start = self._last = time.perf_counter()
        self._initial = initial
        if not enabled:
            return
        try:
            from tqdm import tqdm

            self._bar = tqdm(total=total, initial=initial, unit="tpl", dynamic_ncols=True,
                             desc="templates", file=sys.stderr, smoothing=0.1,
                             mininterval=0.5)
        except ImportError:
            pass

    def update(self, n: int) -> None:
        self.done += n
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.update(n)
            return
        now = time.perf_counter()
        if now - self._last >= 10.0 or self.done == self.total:
            self._last = now
            rate = (self.done - self._initial) / max(now - self._start, 1e-9)
            eta = (self.total - self.done) / rate if rate > 0 else float("inf")
            print(f"templates {self.done}/{self.total} ({rate:.2f}/s, ETA {eta:.0f} s)",
                  file=sys.stderr, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
