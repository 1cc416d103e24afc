"""zenoh sessions, safe by default: loopback only, multicast scouting off.

Every node (``sim run``, ``serve start``, ``serve router``, ``collect record --from-zenoh``) opens its
session through :func:`open_session`, so the defaults live in one place. zenoh's own default listens
on all interfaces (``tcp/[::]:0``) and scouts by multicast; we never do either unless the user asks,
with ``--listen``/``--connect`` endpoints or a ``--config FILE`` (TLS and access control pass through).

Finding each other without multicast: a peer or client with no ``--connect`` (and no config file)
connects to a router on this host, ``tcp/127.0.0.1:7447`` (``serve router``). A peer opens even when
that router is not up yet and keeps retrying in the background; a client (which cannot work without
a router) waits for it, saying so, until ``wait_for_router`` passes or it is stopped. Once connected, peers learn about
each other from the router (gossip) and open direct loopback links, so the router is not on the data
path. Two nodes can also meet without a router: ``--listen tcp/127.0.0.1:PORT`` on one and
``--connect tcp/127.0.0.1:PORT`` on the other.
"""

from __future__ import annotations

import argparse
import logging
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from sim.bus.messages import MessageError, parse_json

log = logging.getLogger("sim.bus.transport")
LOOPBACK = "127.0.0.1"
DEFAULT_ROUTER_PORT = 7447
MODES = ("peer", "client", "router")


class TransportError(RuntimeError):
    """A zenoh configuration or session that cannot be used; the message says which and why."""


@dataclass
class ZenohOptions:
    mode: str | None = "peer"                          # None: the config file's mode (else peer)
    listen: list[str] = field(default_factory=list)    # empty: loopback only (see zenoh_config)
    connect: list[str] = field(default_factory=list)
    config_file: Path | None = None
    wait_for_router: float | None = None               # client mode: s to wait for a router (None: forever)


def zenoh_config(opts: ZenohOptions) -> zenoh.Config:
    """The zenoh configuration for ``opts``; loopback-only unless endpoints are given."""
    if opts.mode is not None and opts.mode not in MODES:
        raise TransportError(f"zenoh mode must be one of {MODES}, got {opts.mode!r}")
    default_listen = zenoh.Config().get_json("listen/endpoints")
    if opts.config_file is not None:
        try:
            conf = zenoh.Config.from_file(str(opts.config_file))
        except Exception as e:  # zenoh raises its own ZError with a parser message
            raise TransportError(f"{opts.config_file}: not a usable zenoh config ({e})") from None
    else:
        conf = zenoh.Config()
    mode = opts.mode or _config_mode(conf)
    conf.insert_json5("mode", f'"{mode}"')
    if opts.listen:
        conf.insert_json5("listen/endpoints", _json_list(opts.listen))
    elif opts.config_file is None or conf.get_json("listen/endpoints") == default_listen:
        port = DEFAULT_ROUTER_PORT if mode == "router" else 0
        conf.insert_json5("listen/endpoints", _json_list([f"tcp/{LOOPBACK}:{port}"]))
    if opts.connect:
        conf.insert_json5("connect/endpoints", _json_list(opts.connect))
    elif opts.config_file is None and mode != "router":
        conf.insert_json5("connect/endpoints", _json_list([default_router_endpoint()]))
    if opts.config_file is None or conf.get_json("scouting/multicast/enabled") is None:
        conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def _config_mode(conf: zenoh.Config) -> str:
    import json

    mode = json.loads(conf.get_json("mode") or "null")
    return mode if mode in MODES else "peer"


def mode_of(opts: ZenohOptions) -> str:
    """The session mode ``opts`` resolve to (the config file's when ``opts.mode`` is None)."""
    return opts.mode or (_config_mode(zenoh_config(opts)) if opts.config_file is not None else "peer")


def default_router_endpoint() -> str:
    """Where peers and clients look for a router when not told: ``serve router`` on this host."""
    return f"tcp/{LOOPBACK}:{DEFAULT_ROUTER_PORT}"


def open_session(opts: ZenohOptions | None = None, stop: threading.Event | None = None) -> zenoh.Session:
    """Open a session (use it as a context manager: a session left open can hang exit).

    A client whose router is not up yet retries every ``RETRY_S`` until ``opts.wait_for_router``
    seconds pass or ``stop`` is set (then :class:`TransportError`)."""
    opts = opts or ZenohOptions()
    conf = zenoh_config(opts)
    t0, said = time.monotonic(), False
    while True:
        try:
            return zenoh.open(conf)
        except Exception as e:
            retry = mode_of(opts) == "client" and "Unable to connect" in str(e)
            waited = time.monotonic() - t0
            if not retry or (opts.wait_for_router is not None and waited >= opts.wait_for_router):
                raise TransportError(f"cannot open zenoh session ({e})") from None
            if not said:
                where = ", ".join(conf_endpoints(conf)) or "the configured endpoints"
                log.warning("cannot reach a zenoh router at %s (not up yet, or refusing our credentials): "
                            "retrying (Ctrl-C to stop)", where)
                said = True
        if stop is not None and stop.wait(RETRY_S):
            raise TransportError("stopped while waiting for a zenoh router")
        if stop is None:
            time.sleep(RETRY_S)


RETRY_S = 0.5


def conf_endpoints(conf: zenoh.Config) -> list[str]:
    import json

    return list(json.loads(conf.get_json("connect/endpoints")) or [])


ANSWER_MAX_BYTES = 1 << 22        # a queryable's JSON answer (a policy's info is ~3 KB)


def query_json(session: zenoh.Session, key: str, timeout: float, max_bytes: int = ANSWER_MAX_BYTES) -> dict:
    """The first answer to a get on ``key``, a JSON object decoded through ``parse_json``.

    Raises TimeoutError when nothing answers within ``timeout`` s, MessageError for an answer that is
    not a size-capped JSON object."""
    for reply in session.get(key, timeout=timeout):
        if reply.ok is not None:
            answer = parse_json(reply.ok.payload.to_bytes(), key, max_bytes=max_bytes)
            if not isinstance(answer, dict):
                raise MessageError(f"{key}: the answer is not a JSON object")
            return answer
    raise TimeoutError(f"{key}: nothing answered within {timeout:g} s")


def json_encoding(schema_name: str) -> zenoh.Encoding:
    """``application/json`` with the message's schema name attached (DESIGN §4)."""
    return zenoh.Encoding.APPLICATION_JSON.with_schema(schema_name)


def free_port() -> int:
    """A TCP port free on loopback right now (tests: one router per test)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((LOOPBACK, 0))
        return s.getsockname()[1]


def add_zenoh_arguments(parser: argparse.ArgumentParser, mode: str = "peer") -> None:
    g = parser.add_argument_group("zenoh (default: loopback only, no multicast scouting)")
    g.add_argument("--mode", choices=MODES, default=None,
                   help=f"zenoh session mode (default: the --config file's, else {mode})")
    parser.set_defaults(zenoh_default_mode=mode)
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--config", type=Path, default=None, metavar="FILE",
                   help="zenoh JSON5 config file (TLS, access control); --listen/--connect override it")
    g.add_argument("--wait-for-router", type=float, default=None, metavar="S",
                   help="client mode: s to wait for a router that is not up yet (default: until Ctrl-C)")


def options_from_args(args: argparse.Namespace) -> ZenohOptions:
    mode = args.mode or (None if args.config is not None else args.zenoh_default_mode)
    return ZenohOptions(mode=mode, listen=list(args.listen), connect=list(args.connect),
                        config_file=args.config, wait_for_router=args.wait_for_router)


def _json_list(items: list[str]) -> str:
    return "[" + ",".join(f'"{i}"' for i in items) + "]"


def listening_addresses(pid: int | str = "self") -> list[tuple[str, int]]:
    """(address, port) of every TCP socket process ``pid`` listens on (Linux ``/proc``).

    How the tests (and a worried user) check that nothing listens beyond loopback.
    """
    import os

    inodes = set()
    fd_dir = f"/proc/{pid}/fd"
    for fd in os.listdir(fd_dir):
        try:
            target = os.readlink(os.path.join(fd_dir, fd))
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out = []
    for table, v6 in (("/proc/net/tcp", False), ("/proc/net/tcp6", True)):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            if f[3] != "0A" or f[9] not in inodes:     # 0A = LISTEN
                continue
            addr_hex, port_hex = f[1].split(":")
            out.append((_proc_address(addr_hex, v6), int(port_hex, 16)))
    return out


def _proc_address(h: str, v6: bool) -> str:
    raw = bytes.fromhex(h)
    # /proc stores each 32-bit word in host (little-endian) order
    raw = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))
    return socket.inet_ntop(socket.AF_INET6 if v6 else socket.AF_INET, raw)


def is_loopback(address: str) -> bool:
    import ipaddress

    ip = ipaddress.ip_address(address)
    if ip.version == 6 and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    return ip.is_loopback
