"""A dependency-free progress bar on stderr, shared by training, recording and benchmarks.

On a terminal it redraws one line at most 10 times a second; in a log (CI, pipes) it prints a line
every 10% so long jobs still show they are alive without flooding the log.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    def __init__(self, total: int, label: str, stream: TextIO | None = None, enabled: bool = True):
        self.total, self.label, self.enabled = max(int(total), 1), label, enabled
        self.stream = stream or sys.stderr
        self.tty = getattr(self.stream, "isatty", lambda: False)()
        self.n, self.t0, self._last_draw, self._last_decile = 0, time.monotonic(), 0.0, -1
        self.postfix = ""

    def update(self, n: int = 1, postfix: str = "") -> None:
        self.n = min(self.n + n, self.total)
        if postfix:
            self.postfix = postfix
        if not self.enabled:
            return
        now = time.monotonic()
        decile = (10 * self.n) // self.total
        if self.tty and (now - self._last_draw > 0.1 or self.n == self.total):
            self._last_draw = now
            self._draw(end="")
        elif not self.tty and decile != self._last_decile:
            self._last_decile = decile
            self._draw(end="\n")

    def _draw(self, end: str) -> None:
        frac = self.n / self.total
        bar = "#" * int(24 * frac)
        el = time.monotonic() - self.t0
        line = f"{self.label} [{bar:<24}] {self.n}/{self.total} {el:5.1f}s {self.postfix}"
        self.stream.write(("\r" + line + "\x1b[K" if self.tty else line) + end)
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
