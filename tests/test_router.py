"""serve router: a Python zenoh router in its own process; two peers meet through it."""

import os
import signal
import subprocess
import sys
import threading

from sim.bus.transport import ZenohOptions, free_port, is_loopback, listening_addresses, open_session


def test_serve_router_connects_peers_listens_on_loopback_and_stops_on_ctrl_c():
    port = free_port()
    p = subprocess.Popen([sys.executable, "-m", "serve.cli", "router", "--listen", f"tcp/127.0.0.1:{port}"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        assert "router" in p.stderr.readline()          # "zenoh router <id> up, listening on ..."
        ep = [f"tcp/127.0.0.1:{port}"]
        got = threading.Event()
        with open_session(ZenohOptions(connect=ep)) as a, open_session(ZenohOptions(connect=ep)) as b:
            sub = a.declare_subscriber("rtest/x", lambda s: got.set())
            for _ in range(100):
                b.put("rtest/x", b"1")
                if got.wait(0.05):
                    break
            sub.undeclare()
        assert got.is_set()
        listening = listening_addresses(p.pid)
        assert (("127.0.0.1", port) in listening) and all(is_loopback(a) for a, _ in listening), listening
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=20)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0 and "Traceback" not in err
