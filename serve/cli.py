"""``serve``: the policy node, a zenoh router, the policy's live info, the closed-loop benchmark.

    serve start --model M          learned motion -> velocity commands for the robot on zenoh
    serve router                   a zenoh router on tcp/127.0.0.1:7447 (what nodes connect to by default)
    serve info                     ask a running policy for its model and live statistics (JSON)
    serve bench                    closed loop at 1 kHz vs the bare zenoh ping-pong floor
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from pathlib import Path

from serve.limits import VelocityLimits
from sim.errors import first_line
from sim.messages import DEFAULT_ROBOT
from sim.transport import TransportError, add_zenoh_arguments, open_session, options_from_args


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="serve", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)

    st = sub.add_parser("start", help="serve a learned motion as velocity commands")
    st.add_argument("--model", type=Path, required=True, help="model file (learn fit)")
    st.add_argument("--robot", default=DEFAULT_ROBOT, help="key prefix (default %(default)s)")
    st.add_argument("--max-speed", type=float, default=VelocityLimits.max_speed, help="m/s (default %(default)s)")
    st.add_argument("--max-accel", type=float, default=VelocityLimits.max_accel, help="m/s² (default %(default)s)")
    st.add_argument("--watchdog", type=float, default=0.05,
                    help="s without states before zero velocity is sent (default %(default)s)")
    st.add_argument("--source", default="", help="name in our commands (default serve.policy/<zenoh id>)")
    add_zenoh_arguments(st)

    rt = sub.add_parser("router", help="run a zenoh router (default tcp/127.0.0.1:7447)")
    add_zenoh_arguments(rt, mode="router")

    inf = sub.add_parser("info", help="print a running policy's model and statistics")
    inf.add_argument("--robot", default=DEFAULT_ROBOT)
    inf.add_argument("--timeout", type=float, default=2.0)
    add_zenoh_arguments(inf)

    b = sub.add_parser("bench", help="closed-loop latency at 1 kHz vs the zenoh ping-pong floor")
    b.add_argument("--out", type=Path, default=Path("bench/results"), help="directory for serve.json / serve.md")
    b.add_argument("--duration", type=float, default=30.0, help="s of each measurement (default %(default)s)")
    return p


def _stop_on_signals() -> threading.Event:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="serve: %(levelname)s: %(message)s", stream=sys.stderr)
    try:
        return _dispatch(args)
    except (TransportError, ValueError, OSError) as e:
        print(f"serve: error: {first_line(e)}", file=sys.stderr)
        return 2


def _dispatch(args: argparse.Namespace) -> int:
    if args.command == "start":
        from serve.policy import PolicyError, PolicySettings, run

        limits = VelocityLimits(max_speed=args.max_speed, max_accel=args.max_accel)
        settings = PolicySettings(model_path=args.model, robot=args.robot, limits=limits,
                                  watchdog=args.watchdog, source=args.source)
        opts = options_from_args(args)
        stop = _stop_on_signals()
        try:
            run(settings, lambda: open_session(opts), stop)
        except PolicyError as e:
            print(f"serve: error: {first_line(e)}", file=sys.stderr)
            return 2
        return 0
    if args.command == "router":
        from serve.router import run_router

        run_router(options_from_args(args), _stop_on_signals())
        return 0
    if args.command == "info":
        from serve.policy import query_info

        with open_session(options_from_args(args)) as session:
            try:
                print(json.dumps(query_info(session, args.robot, args.timeout), indent=2))
            except TimeoutError as e:
                print(f"serve: error: {first_line(e)}", file=sys.stderr)
                return 1
        return 0
    if args.command == "bench":
        from serve.bench import BenchSettings, run as run_bench

        result = run_bench(args.out, BenchSettings(duration=args.duration))
        print(json.dumps(result["summary"], indent=2))
        return 0
    raise AssertionError(args.command)


if __name__ == "__main__":
    sys.exit(main())
