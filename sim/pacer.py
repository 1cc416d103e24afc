"""A fixed-period pacer on the wall clock, shared by the robot's tick and the faces' publishers."""

from __future__ import annotations

import sys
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


HOT_SWITCH_INTERVAL = 1e-4      # s: at most this long a hot loop waits for the GIL another thread holds


class HotLoopGil:
    """While a hot loop runs in this process (between :meth:`enter` and :meth:`exit`, or as a context
    manager), the interpreter hands the GIL over after ``interval`` instead of its default 5 ms: a thread
    that wakes (the tick after its sleep, a zenoh callback bringing the answer) waits at most that long for
    a face's or a side thread's Python to let go of the GIL, instead of up to 5 ms — a late tick. Switches
    happen only while a thread waits for the GIL, so an idle process pays nothing."""

    def __init__(self, interval: float = HOT_SWITCH_INTERVAL):
        self.interval = interval
        self._old: float | None = None

    def enter(self) -> "HotLoopGil":
        self._old = sys.getswitchinterval()
        sys.setswitchinterval(self.interval)
        return self

    def exit(self) -> None:
        if self._old is not None:
            sys.setswitchinterval(self._old)
            self._old = None

    def __enter__(self) -> "HotLoopGil":
        return self.enter()

    def __exit__(self, *exc) -> None:
        self.exit()
