"""Bounded shutdown (DESIGN §6): every long-running process exits within 2 s of SIGINT or SIGTERM with its files
finalised, however the signal lands — because no thread of it can receive either signal (they are blocked in every
thread from the start of ``main`` and taken in one place, :func:`sim.process.stop_on_signals`).

The invariant is read off the kernel (``/proc/<pid>/task/*/status``: every thread's blocked-signal mask); the
bound is measured by stopping each process of :data:`bench.stops.CASES` twice per signal, at a random instant
once it is up, and reading its file back (``make bench`` does it 20 times each and reports the figures).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

from bench.stops import BOUND_S, CASES, _Lines, measure
from sim.bus.transport import free_port


def _blocked(pid: int) -> dict[str, tuple[int, str]]:
    """thread name/tid -> (its blocked-signal mask (SigBlk), where it waits in the kernel), for every thread."""
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            status = open(f"/proc/{pid}/task/{tid}/status").read()
            wchan = open(f"/proc/{pid}/task/{tid}/wchan").read()
        except OSError:
            continue
        fields = dict(line.split(":\t", 1) for line in status.splitlines() if ":\t" in line)
        out[f"{fields['Name'].strip()}/{tid}"] = (int(fields["SigBlk"], 16), wchan)
    return out


def test_no_thread_of_a_running_robot_can_receive_sigint_or_sigterm():
    """sim run with both faces (Foxglove's server threads, zenoh's runtime, PyBullet, the ROS 2 face): every
    thread blocks both signals, so none can have a timed wait interrupted — the cause of the endless waits."""
    p = subprocess.Popen([sys.executable, "-m", "sim.cli", "run", "--task", "reach", "--foxglove", "127.0.0.1:0",
                          "--ros2", "--listen", f"tcp/127.0.0.1:{free_port()}", "--connect",
                          f"tcp/127.0.0.1:{free_port()}"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                         text=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
    err = _Lines(p.stderr.readline)                # read in a thread: a silent process must not block the test
    try:
        assert err.wait_for("robot panda up", 90, p), err.text
        time.sleep(1.0)                               # the faces' threads are running
        masks = _blocked(p.pid)
        wanted = (1 << (signal.SIGINT - 1)) | (1 << (signal.SIGTERM - 1))
        assert len(masks) > 5, masks                  # zenoh, Foxglove and our own threads are there
        # the one exception is the thread that takes them: the kernel lifts its mask while it waits in sigtimedwait
        takers = [name for name, (_, wchan) in masks.items() if "sigtimedwait" in wchan]
        open_to_them = [name for name, (mask, wchan) in masks.items()
                        if mask & wanted != wanted and "sigtimedwait" not in wchan]
        assert len(takers) == 1 and not open_to_them, f"threads that can receive SIGINT/SIGTERM: {open_to_them}"
    finally:
        p.send_signal(signal.SIGINT)
        p.communicate(timeout=30)
    assert p.returncode == 0


def test_every_process_stops_within_two_seconds_of_either_signal_with_its_file_finalised(tmp_path):
    stops = measure(2, tmp_path, CASES)
    assert len(stops) == 2 * 2 * len(CASES)
    bad = [s for s in stops if s.problem is not None or not s.seconds <= BOUND_S]
    assert not bad, "\n".join(f"{s.case} {s.signal}: {s.seconds:.2f} s, {s.problem}" for s in bad)


STUCK = """
import sys, time
from sim.process import stop_on_signals
with stop_on_signals("stuck", force_after=float(sys.argv[1])) as stop:
    print("up", flush=True)
    stop.wait()
    time.sleep(60)                     # a shutdown that never ends
"""


SLEEPER = """
import signal
from sim.process import stop_on_signals
with stop_on_signals("sleeper") as stop:
    print("up", flush=True)
    stop.wait()
    print("stopped by", signal.Signals(stop.signal).name, flush=True)
"""


def _stuck(force_after: float) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", STUCK, str(force_after)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    assert p.stdout.readline() == "up\n"
    return p


def test_a_second_signal_exits_at_once_and_a_stuck_shutdown_is_ended():
    """Ctrl-C twice: the person means now (status 128 + the signal). And a shutdown stuck past ``force_after``
    seconds ends the process anyway (status 1), saying so: the last-resort bound."""
    p = _stuck(60.0)
    p.send_signal(signal.SIGINT)
    time.sleep(0.5)
    t0 = time.monotonic()
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=10)
    assert p.returncode == 128 + signal.SIGINT and "second SIGINT: exiting now" in err, (p.returncode, err)
    assert time.monotonic() - t0 < BOUND_S

    p = _stuck(1.0)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=10)
    assert p.returncode == 1 and "still running 1 s after SIGTERM: exiting now" in err, (p.returncode, err)


def test_a_stop_after_ctrl_z_and_fg_is_still_taken():
    """A process stopped (Ctrl-Z: SIGTSTP/SIGSTOP) for longer than the signal thread's poll and continued (fg:
    SIGCONT) interrupts that thread's wait just as its timeout runs out, when CPython <= 3.12 hands back an
    unfilled siginfo: the signal thread must live on, and a Ctrl-C after it still stop the process."""
    p = subprocess.Popen([sys.executable, "-c", SLEEPER], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert p.stdout.readline() == "up\n"
    for _ in range(3):
        p.send_signal(signal.SIGSTOP)
        time.sleep(0.5)                          # longer than sim.process._POLL
        p.send_signal(signal.SIGCONT)
        time.sleep(0.1)
    t0 = time.monotonic()
    p.send_signal(signal.SIGINT)
    try:
        out, err = p.communicate(timeout=10)
    finally:
        p.kill()
    assert p.returncode == 0 and out.strip() == "stopped by SIGINT", (p.returncode, out, err)
    assert time.monotonic() - t0 < BOUND_S and "Traceback" not in err, err
