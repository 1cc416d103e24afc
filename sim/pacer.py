"""A fixed-period pacer on the wall clock, shared by the robot's tick and the faces' publishers."""

from __future__ import annotations

import time


class Pacer:
    """Sleeps to a fixed period on the wall clock; resynchronises after a long stall (no burst)."""

    def __init__(self, period: float, max_behind: float = 0.05):
        self.period, self.max_behind = period, max_behind
        self.next = time.perf_counter()
        self.overruns = 0

    def wait(self) -> None:
        self.next += self.period
        delay = self.next - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        elif -delay > self.max_behind:
            self.overruns += 1
            self.next = time.perf_counter()
