"""Progress of a long job: a tqdm bar on a terminal, one log line per interval elsewhere.

On a non-TTY (``ray job logs``, CI, a file) a bar redraws itself with carriage returns into one
ever longer line, and Ray Data's own progress block (ten lines every 10 s) drowns the job's
log; :class:`Progress` logs ``generate: 120/1000 samples (12 %), 3.4 samples/s, about 4 min
left`` at most once per ``interval`` seconds, and once at the end.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Callable

log = logging.getLogger("dms_ray.progress")


class Progress:
    """``update(n)`` as samples finish; ``close()`` at the end (logs the final line)."""

    def __init__(self, total: int, desc: str, unit: str = "sample", interval: float = 10.0,
                 tty: bool | None = None, enabled: bool = True,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.total, self.desc, self.unit, self.interval = total, desc, unit, interval
        self.tty = sys.stderr.isatty() if tty is None else tty
        self.enabled, self.clock = enabled, clock
        self.done = 0
        self.logged = -1  # the count of the last line logged
        self.started = self.last = clock()
        self._bar = None
        if enabled and self.tty:
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=desc, unit=unit)

    def set_total(self, total: int) -> None:
        """The total, once it is known (the job's bar starts before its plan is complete)."""
        self.total = total
        if self._bar is not None:
            self._bar.total = total
            self._bar.refresh()

    def update(self, n: int = 1) -> None:
        self.done += n
        if self._bar is not None:
            self._bar.update(n)
        elif self.enabled and self.clock() - self.last >= self.interval:
            self.last, self.logged = self.clock(), self.done
            log.info("%s", self.line())

    def line(self) -> str:
        """``desc: done/total units (pct), rate, time left``."""
        elapsed = max(self.clock() - self.started, 1e-9)
        rate = self.done / elapsed
        pct = 100.0 * self.done / self.total if self.total else 100.0
        left = (self.total - self.done) / rate if rate > 0 else float("inf")
        eta = ("" if self.done >= self.total else ", time left unknown" if left == float("inf")
               else f", about {left / 60:.0f} min left" if left >= 90 else f", about {left:.0f} s left")
        return (f"{self.desc}: {self.done}/{self.total} {self.unit}s ({pct:.0f} %), "
                f"{rate:.2f} {self.unit}s/s{eta}")

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        elif self.enabled and self.logged != self.done:
            log.info("%s", self.line())
