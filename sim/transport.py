"""zenoh sessions, safe by default: loopback only, multicast scouting off.

Every node (``sim run``, ``serve start``, ``serve router``, ``collect record --from-zenoh``) opens its
session through :func:`open_session`, so the defaults live in one place. zenoh's own default listens
on all interfaces (``tcp/[::]:0``) and scouts by multicast; we never do either unless the user asks,
with ``--listen``/``--connect`` endpoints or a ``--config FILE`` (TLS and access control pass through).
"""

from __future__ import annotations

import argparse
import socket
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

LOOPBACK = "127.0.0.1"
DEFAULT_ROUTER_PORT = 7447
MODES = ("peer", "client", "router")


class TransportError(RuntimeError):
    """A zenoh configuration or session that cannot be used; the message says which and why."""


@dataclass
class ZenohOptions:
    mode: str = "peer"
    listen: list[str] = field(default_factory=list)    # empty: loopback only (see zenoh_config)
    connect: list[str] = field(default_factory=list)
    config_file: Path | None = None


def zenoh_config(opts: ZenohOptions) -> zenoh.Config:
    """The zenoh configuration for ``opts``; loopback-only unless endpoints are given."""
    if opts.mode not in MODES:
        raise TransportError(f"zenoh mode must be one of {MODES}, got {opts.mode!r}")
    default_listen = zenoh.Config().get_json("listen/endpoints")
    if opts.config_file is not None:
        try:
            conf = zenoh.Config.from_file(str(opts.config_file))
        except Exception as e:  # zenoh raises its own ZError with a parser message
            raise TransportError(f"{opts.config_file}: not a usable zenoh config ({e})") from None
    else:
        conf = zenoh.Config()
    conf.insert_json5("mode", f'"{opts.mode}"')
    if opts.listen:
        conf.insert_json5("listen/endpoints", _json_list(opts.listen))
    elif opts.config_file is None or conf.get_json("listen/endpoints") == default_listen:
        port = DEFAULT_ROUTER_PORT if opts.mode == "router" else 0
        conf.insert_json5("listen/endpoints", _json_list([f"tcp/{LOOPBACK}:{port}"]))
    if opts.connect:
        conf.insert_json5("connect/endpoints", _json_list(opts.connect))
    if opts.config_file is None or conf.get_json("scouting/multicast/enabled") is None:
        conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def open_session(opts: ZenohOptions | None = None) -> zenoh.Session:
    """Open a session (use it as a context manager: a session left open can hang exit)."""
    conf = zenoh_config(opts or ZenohOptions())
    try:
        return zenoh.open(conf)
    except Exception as e:
        raise TransportError(f"cannot open zenoh session ({e})") from None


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
    g.add_argument("--mode", choices=MODES, default=mode, help=f"zenoh session mode (default {mode})")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--config", type=Path, default=None, metavar="FILE",
                   help="zenoh JSON5 config file (TLS, access control); --listen/--connect override it")


def options_from_args(args: argparse.Namespace) -> ZenohOptions:
    return ZenohOptions(mode=args.mode, listen=list(args.listen), connect=list(args.connect),
                        config_file=args.config)


def _json_list(items: list[str]) -> str:
    return "[" + ",".join(f'"{i}"' for i in items) + "]"
