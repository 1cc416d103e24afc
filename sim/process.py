"""What every long-running node does to its own process: how it stops, how it gives memory back, and
which processes give way to the 1 kHz loop.

**Stopping** (:func:`stop_on_signals`). A node stops within 2 s of SIGINT or SIGTERM, however the signal
lands (DESIGN §6). Python's own handling cannot promise that: the C handler runs in whichever thread
the kernel picks, and a signal that lands in a short timed lock wait (``queue.SimpleQueue.get(timeout=…)``,
``Lock.acquire(timeout=…)``: the robot's tick waits like this every millisecond) can turn it, on CPython
≤ 3.12, into a wait without a timeout (the wait is restarted with a recomputed, already negative timeout,
which means "forever"). So no thread of ours ever receives them:

- SIGINT and SIGTERM are **blocked** in the main thread first thing in ``main`` — before zenoh, the
  Foxglove server, PyBullet or any thread of ours starts; every thread inherits its creator's mask, so
  none of them can be interrupted by these two signals either;
- one thread takes them with ``sigtimedwait`` (a system call with its own timeout, no lock) and sets
  the stop event the node's loops watch. Threads started before ``main`` (OpenBLAS starts its pool when
  numpy is imported) do not block them and may still receive one: Python then runs the handler this
  module installs in the main thread, at its next bytecode, which sets the same event; none of those
  threads waits on a CPython lock, so none can hang;
- a second signal exits at once (status 128 + signal; files may be incomplete), and a process still
  alive ``force_after`` s after the first one says so and exits (status 1): the last-resort bound.

Child processes inherit the blocked mask; the one child a node starts (the camera process) ignores both
signals and ends when its pipe closes. Starting it goes through :func:`signal_mask_kept`: multiprocessing
starts its resource tracker with SIGINT/SIGTERM blocked and then *unblocks* them in the calling thread,
which would put the tick's thread back in reach of the signals.

**Memory** (:func:`return_large_blocks_to_the_os`) fixes glibc's mmap threshold at its default (128 KiB).
glibc otherwise raises the threshold each time a large block is freed (up to 32 MiB), after which large
temporaries — a model check's sample batches, a multi-megabyte payload — come from the heap and stay
in the process's RSS after they are freed. With the threshold fixed they are mapped and unmapped, so
a node's memory returns to its working set after a burst. The hot paths allocate only small blocks.

**A core of its own** (:func:`pin_to_cpus`, ``--cpus`` on ``sim run``, ``serve start`` and ``serve router``).
On a small machine the robot and the policy each wake a thousand times a second; left to the scheduler,
their threads and zenoh's migrate between the cores at every wake-up and start from cold caches on the
other one. Pinned (the robot on one core, the policy and a router on the other) the same loop costs a
fifth less CPU and its late ticks drop several-fold (``bench/results/experiments.md``: pinning). Every
thread of the process is pinned, and every thread it starts inherits the set; a process that gives way
(below) takes every core back, since it runs only when a core is idle anyway, unless it is pinned itself
(``sim view --cpus``: with the CPUs kept awake, an idle-class view left on the robot's core runs whenever the
robot sleeps, and the tick then starts from the view's caches).

**CPUs kept awake** (:func:`cpu_wake_latency`, ``--cpu-latency US`` on the same three commands). Between its
ticks a 1 kHz loop sleeps most of each millisecond, and an idle CPU halts. On a virtual machine a halted vCPU
leaves the guest, and the tick it wakes for starts from cold caches: on the 2-vCPU VM of
``bench/results/experiments.md`` ("CPUs kept awake") the same tick costs about 45 µs of CPU back to back and
120–145 µs with a sleep between ticks, and the wake-up adds tens of µs to every hop between two processes. A
request on Linux's CPU latency QoS (``/dev/cpu_dma_latency``, the one ``cyclictest`` makes) bounds how long
any CPU may take to wake; at 0 the idle CPUs poll instead of halting, and the same tick costs 60–70 µs. The
price is that no CPU of the machine sleeps while the request is held (power, heat; a VM's host sees its vCPUs
busy), so it is an option, not a default. The kernel keeps the request only while the file stays open, so it
ends with the process however that ends.

**Giving way** (:func:`take_only_idle_cpu`). A process that wakes periodically beside the loop — the
camera renderer, ``sim view`` — runs in Linux's ``SCHED_IDLE`` class. A high nice value is not enough: a niced
process that slept since its last burst wakes with the scheduler's credit for that sleep, and EEVDF
lets it run out its slice before a waking tick or policy gets the core back; an idle-class one is
preempted by any waking normal task at once (``bench/results/experiments.md``: two cameras +8.1 →
+0.03 points of late ticks). Only a *process* of its own may do this, never a thread beside the tick:
an idle-class thread preempted while it holds the GIL keeps the tick waiting for as long as the machine
is busy (two CPU hogs: tick gaps of up to 250 ms with the Foxglove view's thread in the idle class,
9 ms with it in the normal class).
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import errno
import logging
import os
import signal
import struct
import sys
import threading
import time
from contextlib import contextmanager
from typing import Callable, Iterable, Iterator

log = logging.getLogger("sim.process")
_M_MMAP_THRESHOLD = -3          # mallopt parameter number (malloc.h)
MMAP_THRESHOLD = 128 * 1024
STOP_SIGNALS = frozenset({signal.SIGINT, signal.SIGTERM})
FORCE_AFTER = 10.0              # s after the first signal: a process still alive then exits anyway
CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"
MAX_CPU_LATENCY_US = 2_000_000_000    # the kernel's "no bound" (PM_QOS_DEFAULT_VALUE)
_POLL = 0.2                     # s: the signal thread's wait (how long it may outlive the context)


class SignalStop(threading.Event):
    """The stop event of a process: set by the first SIGINT/SIGTERM; ``signal`` says which (None: not
    stopped by a signal)."""

    def __init__(self) -> None:
        super().__init__()
        self.signal: int | None = None


class _SignalTaker:
    """What happens when a stop signal arrives (from the signal thread or Python's handler)."""

    def __init__(self, stop: SignalStop, name: str, force_after: float):
        self.stop, self.name, self.force_after = stop, name, force_after
        self.closed = threading.Event()           # the context ended: the process is on its way out
        self._lock = threading.Lock()
        self._count = 0

    def take(self, signum: int) -> None:
        with self._lock:
            self._count += 1
            first = self._count == 1
        sig = signal.Signals(signum).name
        if not first:                              # a person pressing Ctrl-C again means "now"
            _say(f"{self.name}: second {sig}: exiting now (files may be incomplete)")
            os._exit(128 + signum)
        self.stop.signal = signum
        self.stop.set()
        log.info("%s: stopping (again to exit at once)", sig)
        threading.Thread(target=self._bound, args=(sig,), name="stop-bound", daemon=True).start()

    def _bound(self, sig: str) -> None:
        """The last-resort bound: a process still alive ``force_after`` s after the signal exits."""
        time.sleep(self.force_after)
        _say(f"{self.name}: still running {self.force_after:g} s after {sig}: exiting now "
             f"(files may be incomplete); where each thread was:")
        try:
            import faulthandler
            faulthandler.dump_traceback(file=sys.stderr, all_threads=True)   # what held the stop up
        except (OSError, ValueError):
            pass
        os._exit(1)

    def wait_loop(self) -> None:
        """The signal thread: take SIGINT/SIGTERM as they come, until the context ends."""
        while not self.closed.is_set():
            try:
                info = signal.sigtimedwait(STOP_SIGNALS, _POLL)
            except InterruptedError:               # another signal's handler ran meanwhile
                continue
            # CPython <= 3.12 returns an unfilled siginfo (a garbage si_signo) when the wait is interrupted
            # just as its timeout runs out — a Ctrl-Z and fg, a debugger attaching: not a stop signal
            if info is not None and info.si_signo in STOP_SIGNALS and not self.closed.is_set():
                self.take(info.si_signo)


def _say(line: str) -> None:
    try:
        os.write(2, (line + "\n").encode())       # no logging locks: this may run anywhere, any time
    except OSError:
        pass


@contextmanager
def stop_on_signals(name: str, force_after: float = FORCE_AFTER) -> Iterator[SignalStop]:
    """The process's stop event, set by SIGINT/SIGTERM (see the module doc). Enter it first thing in
    ``main``, in the main thread, before any thread starts. Outside the main thread (a test calling a
    CLI's function) it yields an event no signal sets and changes nothing."""
    stop = SignalStop()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    taker = _SignalTaker(stop, name, force_after)
    old_mask = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    old_handlers = {s: signal.signal(s, lambda signum, frame: taker.take(signum)) for s in STOP_SIGNALS}
    threading.Thread(target=taker.wait_loop, name="signals", daemon=True).start()
    try:
        yield stop
    finally:
        taker.closed.set()
        while signal.sigtimedwait(STOP_SIGNALS, 0) is not None:   # one that came as we ended: taken
            pass
        for s, h in old_handlers.items():
            signal.signal(s, h)
        signal.pthread_sigmask(signal.SIG_SETMASK, old_mask)


@contextmanager
def signal_mask_kept() -> Iterator[None]:
    """Run the block with this thread's signal mask restored after it, whatever the block did to it
    (multiprocessing's process start unblocks SIGINT/SIGTERM in the thread that calls it)."""
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, ())
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)


def return_large_blocks_to_the_os() -> bool:
    """Fix the mmap threshold (glibc only; elsewhere a no-op that returns False)."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
        ok = bool(libc is not None and libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD))
    except (OSError, AttributeError):
        ok = False
    if not ok:
        log.debug("mallopt unavailable: large freed blocks may stay in RSS")
    return ok


def parse_cpu_list(text: str) -> frozenset[int]:
    """CPUs written as taskset and ``/proc`` write them: ``0``, ``1,3``, ``0-2,5``. ValueError (naming the
    text) when malformed, empty, or naming a CPU this process may not run on."""
    cpus: set[int] = set()
    try:
        for part in text.split(","):
            first, dash, last = part.strip().partition("-")
            lo, hi = int(first), int(last if dash else first)
            if lo < 0 or hi < lo:
                raise ValueError
            cpus.update(range(lo, hi + 1))
    except ValueError:
        raise ValueError(f"--cpus {text!r}: expected CPU numbers such as 0, 1,3 or 0-2") from None
    allowed = os.sched_getaffinity(0)
    if not cpus <= allowed:
        raise ValueError(f"--cpus {text!r}: CPU {min(cpus - allowed)} is not available here "
                         f"(this process may use {_cpu_list(allowed)})")
    return frozenset(cpus)


def _cpu_list(cpus: Iterable[int]) -> str:
    return ",".join(str(c) for c in sorted(cpus))


def add_cpu_arguments(parser, latency: bool = True) -> None:
    """``--cpus LIST``: the cores a node's every thread runs on (:func:`pin_to_cpus`); with ``latency``,
    ``--cpu-latency US``: the longest wake-up the machine's CPUs may take while the node runs
    (:func:`cpu_wake_latency`)."""
    parser.add_argument("--cpus", default=None, metavar="LIST",
                        help="run every thread on these CPUs, e.g. 0 or 1,3 (default: any). On a small machine, "
                             "give the robot a core of its own and everything else the other")
    if not latency:
        return
    parser.add_argument("--cpu-latency", type=_latency_us, default=None, metavar="US",
                        help="while running, no CPU of the machine may take longer than US µs to wake up (Linux "
                             "CPU latency QoS, /dev/cpu_dma_latency: needs root or write access to it). 0 keeps "
                             "idle CPUs polling: on the 2-vCPU VM of bench/results it halved the 1 kHz loop's CPU "
                             "and latency, at the cost of cores that never sleep (default: no request)")


def _latency_us(text: str) -> int:
    try:
        us = int(text)
    except ValueError:
        us = -1
    if not 0 <= us <= MAX_CPU_LATENCY_US:
        raise argparse.ArgumentTypeError(f"expected whole microseconds from 0 to {MAX_CPU_LATENCY_US}, got {text!r}")
    return us


@contextmanager
def cpu_wake_latency(max_us: int | None, device: str = CPU_LATENCY_DEVICE) -> Iterator[int | None]:
    """Hold a CPU latency QoS request of ``max_us`` µs (module doc) for the block; None holds nothing. The request
    is the open file: the kernel drops it when the block closes it or the process ends. OSError naming the
    device and what it takes when the request cannot be made (the caller asked for it: it is not skipped)."""
    if max_us is None:
        yield None
        return
    if not 0 <= max_us <= MAX_CPU_LATENCY_US:
        raise ValueError(f"--cpu-latency {max_us}: expected whole microseconds from 0 to {MAX_CPU_LATENCY_US}")
    try:
        fd = os.open(device, os.O_WRONLY | os.O_CLOEXEC)
    except OSError as e:
        hint = " (it takes root, or write access to the device)" if e.errno in (errno.EACCES, errno.EPERM) else ""
        raise OSError(f"--cpu-latency {max_us}: cannot request it on {device}: {e.strerror}{hint}") from None
    try:
        try:
            os.write(fd, struct.pack("i", max_us))   # the device takes one native 32-bit integer
        except OSError as e:
            raise OSError(f"--cpu-latency {max_us}: {device} refused the request: {e.strerror}") from None
        log.info("CPU wake-up latency held at %d µs while running", max_us)
        yield max_us
    finally:
        os.close(fd)


def held_cpu_latency(device: str = CPU_LATENCY_DEVICE) -> int | None:
    """The machine's current CPU latency bound in µs (the smallest request held; 2000000000: none), None if
    unreadable."""
    try:
        with open(device, "rb") as f:
            return struct.unpack("i", f.read(4))[0]
    except (OSError, struct.error):
        return None


def _threads() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [0]                                                   # 0: the calling thread


def _for_every_thread(apply: Callable[[int], None]) -> None:
    """``apply(tid)`` to every thread of this process (Linux schedules threads, not processes)."""
    for tid in _threads():
        try:
            apply(tid)
        except ProcessLookupError:                                   # a thread that has ended since
            pass


def _set_affinity_of_every_thread(cpus: Iterable[int]) -> None:
    _for_every_thread(lambda tid: os.sched_setaffinity(tid, cpus))


def pin_to_cpus(text: str | None) -> frozenset[int] | None:
    """Run every thread of this process, and every thread they start, on the CPUs ``text`` names
    (:func:`parse_cpu_list`); None leaves the scheduler's choice. Returns the set. Call it early, but it
    also moves threads already running (zenoh's, BLAS's)."""
    if text is None:
        return None
    cpus = parse_cpu_list(text)
    _set_affinity_of_every_thread(cpus)
    log.info("running on CPU %s", _cpu_list(cpus))
    return cpus


def take_only_idle_cpu() -> str:
    """Put this process in ``SCHED_IDLE`` — every thread it has (Linux schedules threads, not processes)
    and, inherited, every thread they start — or at nice 19 where the class is missing, on every core it may
    use (a pin inherited from the node that started it is undone); returns which.
    For a process whose every thread may wait while the machine is busy (module doc: never a process
    with a thread that shares a GIL with the tick)."""
    try:      # idle time on any core will do: undo a pin inherited from a node (the kernel keeps our cpuset's)
        _set_affinity_of_every_thread(range(os.cpu_count() or 1))
    except OSError:
        pass
    try:
        _for_every_thread(lambda tid: os.sched_setscheduler(tid, os.SCHED_IDLE, os.sched_param(0)))
        return "SCHED_IDLE"
    except (AttributeError, OSError):
        try:
            os.nice(19)
        except OSError:
            pass
        return "nice 19"
