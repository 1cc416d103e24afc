"""The edge of every node: where untrusted samples enter, and where what is refused is accounted for.

:class:`Inbox` is the one hand-off from a transport callback (zenoh, WebSocket, CDR) to the worker
thread that decodes: the callback only measures the payload and queues it — a payload over
``max_bytes`` is dropped *without being copied*, and at most ``capacity`` samples and ``budget`` bytes
wait: past either, the oldest are dropped (a worker that far behind needs the newest command or state,
not a backlog), so memory stays bounded whatever arrives.

:class:`DropLog` counts every input a node refuses, by reason, and logs it without flooding: the
first drop of each reason at once, then at most one line per ``interval`` seconds per reason, carrying
the number suppressed since; :func:`throttle_library_log` does the same to a library's own log (a WebSocket
server's line per bad client message). Decoding itself is :mod:`sim.bus.messages` (nothing but ``MessageError``).
"""

from __future__ import annotations

import logging
import queue
import re
import threading
import time
from typing import Any, Callable, Iterator

from sim.bus.messages import MAX_PAYLOAD_BYTES

INBOX_CAPACITY = 1024        # samples waiting for a worker; at 1 kHz, one second of backlog
INBOX_BUDGET = 8 * 1024 * 1024   # payload bytes waiting for a worker
MAX_TRACKED_NAMES = 64       # distinct publisher names remembered (a forger could invent millions)


class DropLog:
    """Thread-safe counters of refused inputs, with throttled logging (see the module doc)."""

    def __init__(self, logger: logging.Logger, interval: float = 1.0, reasons: tuple[str, ...] = ()):
        """``reasons``: counters shown from the start, at zero."""
        self.logger, self.interval = logger, interval
        self._lock = threading.Lock()
        self._counts: dict[str, int] = dict.fromkeys(reasons, 0)
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def drop(self, reason: str, message: str) -> None:
        """Count one refused input of ``reason``; ``message`` names the key and the problem."""
        now = time.monotonic()
        with self._lock:
            self._counts[reason] = self._counts.get(reason, 0) + 1
            if now - self._last.get(reason, -1e18) < self.interval:
                self._suppressed[reason] = self._suppressed.get(reason, 0) + 1
                return
            self._last[reason] = now
            extra = self._suppressed.pop(reason, 0)
        self.logger.warning("dropped (%s): %s%s", reason, message,
                            f" (+{extra} more since the last report)" if extra else "")

    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())


class ThrottledLibraryLog(logging.Handler):
    """A library's log (a logger hierarchy we do not write ourselves) passed on to the root logger with
    the throttling of :class:`DropLog`: per kind of line — the message with its numbers blanked, so
    5000 "unknown channel: N" lines are one kind — the first at once, then at most one per ``interval``
    seconds carrying the number suppressed since. At most ``MAX_KINDS`` kinds are remembered (an
    outsider could make up more): the rest share one. ``explain`` maps a substring of a message to a
    sentence appended to it (what the library does not say). Install with :func:`throttle_library_log`."""

    MAX_KINDS = 256

    def __init__(self, interval: float = 1.0, explain: dict[str, str] | None = None):
        super().__init__(logging.DEBUG)
        self.interval, self.explain = interval, dict(explain or {})
        self._lock = threading.Lock()
        self._last: dict[tuple, float] = {}
        self._suppressed: dict[tuple, int] = {}

    def emit(self, record: logging.LogRecord) -> None:
        text = record.getMessage()
        kind = (record.name, record.levelno, _NUMBERS.sub("#", text[:200]))
        now = time.monotonic()
        with self._lock:
            if kind not in self._last and len(self._last) >= self.MAX_KINDS:
                kind = (record.name, record.levelno, "<other>")
            if now - self._last.get(kind, -1e18) < self.interval:
                self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
                return
            self._last[kind] = now
            extra = self._suppressed.pop(kind, 0)
        for needle, sentence in self.explain.items():
            if needle in text:
                text = f"{text} ({sentence})"
        if extra:
            text = f"{text} (+{extra} more like it since the last report)"
        record.msg, record.args = text, ()
        logging.getLogger().handle(record)


_NUMBERS = re.compile(r"\d+")


def throttle_library_log(name: str, interval: float = 1.0, explain: dict[str, str] | None = None) -> None:
    """Route every record of logger ``name`` and its children through one :class:`ThrottledLibraryLog`
    (its records stop propagating to the root directly: the handler passes on what it keeps).
    Idempotent: a second call keeps the first handler."""
    lib = logging.getLogger(name)
    if any(isinstance(h, ThrottledLibraryLog) for h in lib.handlers):
        return
    lib.addHandler(ThrottledLibraryLog(interval, explain))
    lib.propagate = False


class Inbox:
    """A bounded, size-capped queue of ``(arrival perf_counter, sample)`` fed by a transport callback.

    Bounds: each payload at most ``max_bytes``; at most ``capacity`` samples and ``budget`` payload
    bytes waiting (past either, the oldest waiting samples are dropped). ``size_of(sample)`` and
    ``key_of(sample)`` read a sample without copying its payload (the default ones fit zenoh samples).
    The instance itself is the callback.
    """

    def __init__(self, drops: DropLog, max_bytes: int = MAX_PAYLOAD_BYTES, capacity: int = INBOX_CAPACITY,
                 budget: int = INBOX_BUDGET, size_of: Callable[[Any], int] = lambda s: len(s.payload),
                 key_of: Callable[[Any], str] = lambda s: str(s.key_expr)):
        if max_bytes <= 0 or capacity <= 0 or budget < max_bytes:
            raise ValueError(f"inbox needs a positive size cap and capacity and a budget of at least the cap, "
                             f"got {max_bytes}, {capacity}, {budget}")
        self.drops, self.max_bytes, self.capacity, self.budget = drops, max_bytes, capacity, budget
        self._size_of, self._key_of = size_of, key_of
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._bytes = 0                 # payload bytes waiting; each item is subtracted by whoever takes it

    def __call__(self, sample: Any) -> None:
        n = self._size_of(sample)
        if n > self.max_bytes:
            self.drops.drop("oversize", f"{self._key_of(sample)}: {n}-byte payload over the "
                                        f"{self.max_bytes}-byte cap")
            return
        dropped = 0
        with self._lock:
            while self._q.qsize() >= self.capacity or self._bytes + n > self.budget:
                try:
                    old = self._q.get_nowait()
                except queue.Empty:        # the worker took them meanwhile
                    break
                if old is not None:
                    self._bytes -= old[2]
                    dropped += 1
            self._bytes += n
            self._q.put((time.perf_counter(), sample, n))
        if dropped:
            self.drops.drop("overflow", f"{self._key_of(sample)}: the worker fell {self.capacity} samples or "
                                        f"{self.budget} bytes behind; dropped the {dropped} oldest")

    def _taken(self, item: tuple | None) -> tuple[float, Any] | None:
        if item is None:
            return None
        with self._lock:
            self._bytes -= item[2]
        return item[0], item[1]

    def get(self, timeout: float | None = None) -> tuple[float, Any] | None:
        """The oldest waiting sample; None after ``close`` (or, with a timeout, raises queue.Empty)."""
        return self._taken(self._q.get(timeout=timeout))

    def get_nowait(self) -> tuple[float, Any] | None:
        return self._taken(self._q.get_nowait())

    def until(self, stop: threading.Event, poll: float = 0.5) -> Iterator[Any]:
        """The samples, oldest first, as they arrive, until ``stop`` is set or :meth:`close` is called
        (a worker loop: ``for sample in inbox.until(stop): ...``)."""
        while not stop.is_set():
            try:
                item = self.get(timeout=poll)
            except queue.Empty:
                continue
            if item is None:
                return
            yield item[1]

    def close(self) -> None:
        """Wake the worker with None: it should stop."""
        self._q.put(None)

    def __len__(self) -> int:
        return self._q.qsize()


class NameBook:
    """Counts per publisher name, remembering at most ``limit`` names (the rest count as ``"<other>"``)."""

    def __init__(self, limit: int = MAX_TRACKED_NAMES):
        self.limit = limit
        self.counts: dict[str, int] = {}

    def note(self, name: str) -> bool:
        """Count ``name``; True the first time it is seen."""
        if name not in self.counts and len(self.counts) >= self.limit:
            name = "<other>"
        first = name not in self.counts
        self.counts[name] = self.counts.get(name, 0) + 1
        return first
