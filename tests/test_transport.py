"""sim.bus.transport: zenoh sessions are loopback-only without multicast unless asked otherwise."""

import json
import threading
import time

import pytest

from sim.bus.transport import (DEFAULT_ROUTER_PORT, TransportError, ZenohOptions, free_port, is_loopback,
                               listening_addresses, open_session, zenoh_config)


def _conf(opts):
    c = zenoh_config(opts)
    return tuple(json.loads(c.get_json(k)) for k in
                 ("listen/endpoints", "connect/endpoints", "scouting/multicast/enabled"))


def test_defaults_are_loopback_and_no_multicast():
    listen, connect, multicast = _conf(ZenohOptions())
    assert listen == ["tcp/127.0.0.1:0"]
    assert connect == [f"tcp/127.0.0.1:{DEFAULT_ROUTER_PORT}"]       # a local `serve router`
    assert multicast is False
    listen, connect, multicast = _conf(ZenohOptions(mode="router"))
    assert listen == [f"tcp/127.0.0.1:{DEFAULT_ROUTER_PORT}"] and connect == [] and multicast is False


def test_explicit_endpoints_win():
    listen, connect, _ = _conf(ZenohOptions(listen=["tcp/127.0.0.1:9"], connect=["tcp/127.0.0.1:8"]))
    assert listen == ["tcp/127.0.0.1:9"] and connect == ["tcp/127.0.0.1:8"]


def test_config_file_passes_through_and_bad_file_is_one_line(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text(json.dumps({"listen": {"endpoints": ["tcp/127.0.0.1:7000"]},
                             "scouting": {"multicast": {"enabled": False}}}))
    listen, connect, multicast = _conf(ZenohOptions(config_file=f))
    assert listen == ["tcp/127.0.0.1:7000"] and multicast is False
    bad = tmp_path / "bad.json5"
    bad.write_text("{ this is : not json5 ,,, ")
    with pytest.raises(TransportError, match="bad.json5"):
        zenoh_config(ZenohOptions(config_file=bad))
    with pytest.raises(TransportError, match="mode"):
        zenoh_config(ZenohOptions(mode="satellite"))


def test_default_session_listens_on_loopback_only():
    before = set(listening_addresses())
    with open_session():
        new = set(listening_addresses()) - before
        assert new, "a peer listens somewhere (loopback) so other peers can reach it"
        assert all(is_loopback(a) for a, _ in new), new


def test_asking_for_all_interfaces_is_visible():
    """The check above can fail: an explicit wildcard listener is seen as non-loopback."""
    before = set(listening_addresses())
    with open_session(ZenohOptions(listen=[f"tcp/0.0.0.0:{free_port()}"])):
        new = set(listening_addresses()) - before
        assert any(not is_loopback(a) for a, _ in new), new


def test_two_peers_meet_through_a_router_on_a_free_port():
    port = free_port()
    got, ev = [], threading.Event()
    with open_session(ZenohOptions(mode="router", listen=[f"tcp/127.0.0.1:{port}"])), \
            open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"])) as a, \
            open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"])) as b:
        sub = a.declare_subscriber("test/transport", lambda s: (got.append(s.payload.to_bytes()), ev.set()))
        for _ in range(100):
            b.put("test/transport", b"hello")
            if ev.wait(0.05):
                break
        sub.undeclare()
    assert got and got[0] == b"hello"


def test_a_client_waits_for_a_router_that_is_not_up_yet():
    port = free_port()
    opened, errors = threading.Event(), []

    def client():
        try:
            with open_session(ZenohOptions(mode="client", connect=[f"tcp/127.0.0.1:{port}"])):
                opened.set()
        except Exception as e:  # noqa: BLE001 - the test reports whatever it was
            errors.append(e)

    t = threading.Thread(target=client, daemon=True)
    t.start()
    time.sleep(1.5)                                  # the old behaviour: exit after 0.2 s
    assert not opened.is_set() and not errors
    with open_session(ZenohOptions(mode="router", listen=[f"tcp/127.0.0.1:{port}"])):
        assert opened.wait(10), errors
    t.join(10)


def test_a_client_gives_up_after_its_wait_and_stops_on_request():
    opts = ZenohOptions(mode="client", connect=[f"tcp/127.0.0.1:{free_port()}"], wait_for_router=0.6)
    t0 = time.monotonic()
    with pytest.raises(TransportError, match="cannot open zenoh session"):
        open_session(opts)
    assert 0.5 < time.monotonic() - t0 < 5
    stop = threading.Event()
    threading.Timer(0.3, stop.set).start()
    with pytest.raises(TransportError, match="stopped while waiting"):
        open_session(ZenohOptions(mode="client", connect=[f"tcp/127.0.0.1:{free_port()}"]), stop)
