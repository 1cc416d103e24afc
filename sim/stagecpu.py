"""Per-stage CPU time of a hot loop (the robot's tick, the policy's answer), measured on the loop's own thread.

A loop marks the end of each span of work with :meth:`StageCpu.mark` naming the stage it belongs to (a
stage may get several spans; a span of waiting belongs to none); each stage's cost is the thread's CPU
time (``CLOCK_THREAD_CPUTIME_ID``) of its spans — what the loop itself burnt, whatever else the
machine runs, and without the time it sleeps or waits for a lock. Reading that clock is a system call
(~1–2 µs here), so only every ``every``-th iteration is measured (``every`` is odd: a loop that does
heavier work every 2nd or 4th iteration is sampled in all of its phases). The latest ``window`` samples
are kept; :meth:`summary` gives the median, p99 and mean of each stage and of their sum, in µs.
"""

from __future__ import annotations

import time

import numpy as np


class StageCpu:
    """``sample()`` at the start of an iteration says whether to measure it; then ``mark(stage)`` at the end of
    each span (``mark(None)``: a span that belongs to no stage, e.g. a wait), ``done()`` at the end."""

    def __init__(self, stages: tuple[str, ...], every: int = 7, window: int = 8192):
        self.stages = stages
        self.every = max(1, every | 1)
        self._data = np.zeros((window, len(stages)))
        self._n = 0
        self._k = 0
        self._row = [0.0] * len(stages)
        self._last = 0
        self.on = False

    def sample(self) -> bool:
        self._k += 1
        self.on = self._k % self.every == 0
        if self.on:
            self._row = [0.0] * len(self.stages)
            self._last = time.thread_time_ns()
        return self.on

    def mark(self, stage: int | None) -> None:
        """End a span: its CPU goes to stage number ``stage`` (None: to no stage)."""
        if self.on:
            now = time.thread_time_ns()
            if stage is not None:
                self._row[stage] += (now - self._last) * 1e-3
            self._last = now

    def done(self) -> None:
        if self.on:
            self._data[self._n % len(self._data)] = self._row
            self._n += 1
        self.on = False

    def add(self, row: tuple[float, ...]) -> None:
        """Record one iteration measured elsewhere (µs per stage)."""
        self._data[self._n % len(self._data)] = row
        self._n += 1

    def summary(self) -> dict:
        """{stage: {p50, p99, mean}} in µs, ``total`` the per-iteration sum; ``n`` samples."""
        d = self._data[:min(self._n, len(self._data))]
        if not len(d):
            return {"n": 0}
        out: dict = {"n": int(len(d)), "every": self.every}
        for name, col in zip(self.stages + ("total",), list(d.T) + [d.sum(axis=1)]):
            out[name] = {"p50": float(np.median(col)), "p99": float(np.percentile(col, 99)), "mean": float(col.mean())}
        return out
