"""``--cpus``: a node's every thread on the cores it was given (sim.process.pin_to_cpus), and serve bench's
placement of the measured processes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from processes import read_until, thread_cpus
from serve.bench import DEFAULTS, Placement, placement
from sim.bus.transport import free_port
from sim.process import parse_cpu_list

CPUS = sorted(os.sched_getaffinity(0))
assert len(CPUS) >= 2, "the pinning tests need a machine with two CPUs (the one the loop is measured on)"
LAST = str(CPUS[-1])


def test_cpu_lists_read_as_taskset_writes_them():
    assert parse_cpu_list(str(CPUS[0])) == {CPUS[0]}
    assert parse_cpu_list(",".join(map(str, CPUS))) == set(CPUS)
    assert parse_cpu_list(f"{CPUS[0]}-{CPUS[1]}") == set(range(CPUS[0], CPUS[1] + 1))
    for bad in ("", "x", "1-0", "-1", "0,,1", "0-"):
        with pytest.raises(ValueError, match="expected CPU numbers"):
            parse_cpu_list(bad)
    with pytest.raises(ValueError, match=f"CPU {max(CPUS) + 1} is not available here"):
        parse_cpu_list(str(max(CPUS) + 1))


def test_a_router_runs_every_thread_on_its_cpus_zenohs_included():
    port = free_port()
    p = subprocess.Popen([sys.executable, "-m", "serve.cli", "router", "--cpus", LAST,
                          "--listen", f"tcp/127.0.0.1:{port}"], stderr=subprocess.PIPE, text=True)
    try:
        read_until(p, "up, listening")
        assert len(os.listdir(f"/proc/{p.pid}/task")) > 2          # zenoh's runtime threads are there
        assert thread_cpus(p.pid) == {LAST}
    finally:
        p.send_signal(signal.SIGINT)
        p.wait(timeout=20)


def test_the_robot_ticks_on_its_cpu_and_says_so():
    p = subprocess.Popen([sys.executable, "-m", "sim.cli", "run", "--robot", "pin", "--duration", "3", "--cpus", LAST,
                          "--listen", f"tcp/127.0.0.1:{free_port()}"], stderr=subprocess.PIPE, text=True)
    err = read_until(p, f"running on CPU {LAST}")
    seen: set[str] = set()
    for _ in range(5):                         # while it starts zenoh, the world and the tick
        seen |= thread_cpus(p.pid)
        time.sleep(0.2)
    err += p.communicate(timeout=30)[1]
    assert p.returncode == 0, err
    assert seen == {LAST}
    assert json.loads(err.strip().splitlines()[-1])["ticks"] > 0
    assert "give the robot a core of its own" not in err


def test_an_unpinned_robot_on_a_small_machine_says_how_to_pin_it():
    r = subprocess.run([sys.executable, "-m", "sim.cli", "run", "--robot", "hint", "--duration", "0.2",
                        "--listen", f"tcp/127.0.0.1:{free_port()}"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    hint = (f"{len(CPUS)} CPUs: give the robot a core of its own and keep the CPUs awake (--cpus {CPUS[0]} "
            f"--cpu-latency 0 here, --cpus {CPUS[1]} --cpu-latency 0 on serve start)")
    assert (hint in r.stderr) == (len(CPUS) <= 4), r.stderr


@pytest.mark.parametrize("argv", [["serve.cli", "router"], ["sim.cli", "run", "--duration", "0.1"]])
def test_a_cpu_the_machine_lacks_is_one_line_naming_it(argv):
    r = subprocess.run([sys.executable, "-m", *argv, "--cpus", str(max(CPUS) + 1)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1].endswith(f"CPU {max(CPUS) + 1} is not available here "
                                                      f"(this process may use {','.join(map(str, CPUS))})")
    assert "Traceback" not in r.stderr


def test_a_process_that_gives_way_takes_every_core_back():
    """A camera renderer started by a pinned robot inherits its pin; in the idle class it may use any core."""
    code = ("import os; from sim.process import pin_to_cpus, take_only_idle_cpu; pin_to_cpus(%r); "
            "a = sorted(os.sched_getaffinity(0)); take_only_idle_cpu(); print(a, sorted(os.sched_getaffinity(0)))")
    out = subprocess.run([sys.executable, "-c", code % LAST], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.split("] [") == [f"[{LAST}", ", ".join(map(str, CPUS)) + "]\n"]


def test_a_pinned_sim_view_gives_way_on_its_own_cpus_only():
    """``sim view --cpus N``: idle class, and every thread (zenoh's, the Foxglove server's) on CPU N, off the robot's."""
    p = subprocess.Popen([sys.executable, "-m", "sim.cli", "view", "--cpus", LAST, "--foxglove", f"127.0.0.1:{free_port()}",
                          "--listen", f"tcp/127.0.0.1:{free_port()}"], stderr=subprocess.PIPE, text=True)
    try:
        read_until(p, "Foxglove live view on ws:")
        threads = [int(t) for t in os.listdir(f"/proc/{p.pid}/task")]
        assert len(threads) > 3 and thread_cpus(p.pid) == {LAST}
        assert {os.sched_getscheduler(t) for t in threads} == {os.SCHED_IDLE}
    finally:
        p.send_signal(signal.SIGINT)
        p.wait(timeout=20)


def test_the_bench_gives_the_robot_a_core_and_the_policy_another_and_keeps_the_cpus_awake():
    assert placement(True) == Placement(robot=str(CPUS[0]), policy=str(CPUS[1]))
    assert placement(False) == DEFAULTS
    assert placement(True, 0) == Placement(robot=str(CPUS[0]), policy=str(CPUS[1]), cpu_latency=0)   # root here
    assert placement(False, 0) == Placement(cpu_latency=0)
    assert Placement("0", "1").args("robot") == ["--cpus", "0"] and Placement("0", "1").args("policy") == ["--cpus", "1"]
    assert Placement("0", "1", 0).args("policy") == ["--cpus", "1", "--cpu-latency", "0"]
    assert DEFAULTS.args("robot") == []
