"""Progress of a long stage: a bar on stderr (a line every tenth when stderr is not a terminal) and a log line each
quarter in the Prefect run's logs."""

from __future__ import annotations

import sys
import time


class ProgressBar:
    """Call with (done, total, *anything) as work advances."""

    def __init__(self, label: str, logger=None):
        self.label = label
        self.logger = logger
        self.tty = sys.stderr.isatty()
        self.last_tenth = -1
        self.last_quarter = -1
        self.started = time.perf_counter()

    def __call__(self, done: int, total: int, *_) -> None:
        fraction = done / max(total, 1)
        elapsed = time.perf_counter() - self.started
        if self.tty:
            bar = "#" * int(30 * fraction)
            end = "\n" if done >= total else ""
            print(f"\r{self.label:>10} [{bar:<30}] {done}/{total} {elapsed:6.1f}s", end=end, file=sys.stderr,
                  flush=True)
        elif int(10 * fraction) > self.last_tenth:
            self.last_tenth = int(10 * fraction)
            print(f"{self.label}: {done}/{total} ({elapsed:.1f}s)", file=sys.stderr, flush=True)
        if self.logger is not None and int(4 * fraction) > self.last_quarter:
            self.last_quarter = int(4 * fraction)
            self.logger.info("%s: %d/%d after %.1f s", self.label, done, total, elapsed)
