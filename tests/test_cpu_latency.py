"""``--cpu-latency``: a node holds a CPU latency QoS request while it runs (sim.process.cpu_wake_latency), the
kernel drops it when the node ends, and a value or a device it cannot use is one line naming it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import uuid

import pytest

from processes import read_until, thread_cpus
from sim.bus.transport import free_port
from sim.process import CPU_LATENCY_DEVICE, cpu_wake_latency, held_cpu_latency

assert os.path.exists(CPU_LATENCY_DEVICE), f"these tests need Linux's CPU latency QoS device, {CPU_LATENCY_DEVICE}"


@pytest.mark.parametrize("argv, ready", [
    (["serve.cli", "router"], "up, listening"),
    (["sim.cli", "run", "--duration", "30", "--robot", "latency"], "up (1000 Hz real time)"),
])
def test_a_node_holds_the_request_while_it_runs_and_the_kernel_drops_it_after(argv, ready):
    before = held_cpu_latency()
    assert before is not None and before > 0, f"another process holds a CPU latency request ({before} µs)"
    p = subprocess.Popen([sys.executable, "-m", *argv, "--cpu-latency", "0", "--listen", f"tcp/127.0.0.1:{free_port()}"],
                         stderr=subprocess.PIPE, text=True)
    try:
        read_until(p, ready)
        assert held_cpu_latency() == 0
    finally:
        p.send_signal(signal.SIGINT)
        p.wait(timeout=20)
    assert held_cpu_latency() == before


def test_a_request_ends_with_its_block_and_none_requests_nothing():
    before = held_cpu_latency()
    with cpu_wake_latency(None) as held:
        assert held is None and held_cpu_latency() == before
    with cpu_wake_latency(50) as held:
        assert held == 50 and held_cpu_latency() == min(50, before)
    assert held_cpu_latency() == before


def test_a_device_that_cannot_take_the_request_is_one_line_naming_it(tmp_path):
    missing = tmp_path / "cpu_dma_latency"
    with pytest.raises(OSError) as e:
        with cpu_wake_latency(0, device=str(missing)):
            pass
    assert str(e.value) == f"--cpu-latency 0: cannot request it on {missing}: No such file or directory"


@pytest.mark.parametrize("argv", [["serve.cli", "router"], ["sim.cli", "run", "--duration", "0.1"],
                                  ["collect.cli", "teleop"], ["collect.cli", "replay", "run.mcap"]])
@pytest.mark.parametrize("bad", ["-1", "x", "2000000001", "0.5"])
def test_a_bad_latency_is_one_line_naming_it(argv, bad):
    r = subprocess.run([sys.executable, "-m", *argv, "--cpu-latency", bad], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert (f"argument --cpu-latency: expected whole microseconds from 0 to 2000000000, got {bad!r}"
            in r.stderr.strip().splitlines()[-1]), r.stderr
    assert "Traceback" not in r.stderr


def test_a_person_teleoperating_keeps_the_robot_on_its_core_and_the_cpus_awake(tmp_path):
    """``collect teleop`` starts its robot in its own process: with ``--cpus 0 --cpu-latency 0`` (typed in a terminal,
    tmux here) every thread of it runs on CPU 0 and the request is held until the person quits with Esc."""
    from test_teleop_keyboard import Tmux, _need

    _need("tmux", "tmux")
    before = held_cpu_latency()
    out = tmp_path / "pinned.mcap"
    term = Tmux(f"{sys.executable} -m collect.cli teleop -o {out} --robot pin{uuid.uuid4().hex[:6]} --cpus 0 "
                f"--cpu-latency 0 --listen tcp/127.0.0.1:{free_port()}")
    try:
        term.wait_for(r"done 0 discarded 0", timeout=90)
        assert held_cpu_latency() == 0
        found = subprocess.run(["pgrep", "-f", f"collect.cli teleop -o {out}"], capture_output=True, text=True,
                               check=True).stdout.split()
        (pid,) = [p for p in found                  # the teleop process, not tmux's shell
                  if open(f"/proc/{p}/cmdline").read().split("\0")[0] == sys.executable]
        assert len(os.listdir(f"/proc/{pid}/task")) > 3      # the tick, the terminal, zenoh's runtime
        assert thread_cpus(int(pid)) == {"0"}
        term.keys("Escape")
        term.wait_for(r"EXIT=0", timeout=60)
    finally:
        term.kill()
    assert held_cpu_latency() == before
