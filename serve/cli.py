"""``serve``: the policy node, a zenoh router, the policy's live info, the closed-loop benchmark.

    serve start --model M          learned motion -> velocity commands for the robot on zenoh
    serve start --model M --ros2   the same for a ROS 2 robot (PoseStamped in, TwistStamped out, rmw_zenoh)
    serve router                   a zenoh router on tcp/127.0.0.1:7447 (what nodes connect to by default)
    serve info                     ask a running policy for its model and live statistics (JSON)
    serve bench                    closed loop at 1 kHz vs the bare zenoh ping-pong floor (peer and via a router)
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
from pathlib import Path

# One BLAS thread unless the user asked for more. OpenBLAS reads this once, when numpy is first imported (by
# the imports below): the matrices here are small and the machine is shared with the 1 kHz loop.
os.environ.setdefault("OMP_NUM_THREADS", "1")

from serve.swap import SwapSettings
from sim.bus.limits import VelocityLimits
from sim.bus.messages import DEFAULT_ROBOT, MAX_PAYLOAD_BYTES
from sim.bus.transport import TransportError, add_zenoh_arguments, open_session, options_from_args
from sim.errors import first_line
from sim.faces.foxglove import add_foxglove_argument
from sim.process import add_cpu_arguments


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
    st.add_argument("--max-payload", type=int, default=MAX_PAYLOAD_BYTES, metavar="BYTES",
                    help="larger states are dropped unread (default %(default)s)")
    sw = st.add_argument_group("model swaps (a changed --model file, or a path put on <robot>/policy/model)")
    sw.add_argument("--model-dir", type=Path, default=None, metavar="DIR",
                    help="serve only model files inside DIR (default: any path)")
    sw.add_argument("--max-model-bytes", type=int, default=SwapSettings.max_bytes, metavar="BYTES",
                    help="larger model files are refused unread (default %(default)s)")
    sw.add_argument("--swap-time-limit", type=float, default=SwapSettings.time_limit, metavar="S",
                    help="s to read and check a new model before it is refused (default %(default)s)")
    sw.add_argument("--no-model-check", action="store_true",
                    help="serve models without running learn check's fast form first (not recommended)")
    ros = st.add_argument_group("ROS 2 (rmw_zenoh): drive a robot that publishes its end-effector pose")
    ros.add_argument("--ros2", action="store_true",
                     help="take geometry_msgs/PoseStamped, send geometry_msgs/TwistStamped (instead of lfd.* JSON)")
    ros.add_argument("--pose-topic", default="", metavar="TOPIC", help="default /<robot>/ee_pose")
    ros.add_argument("--cmd-topic", default="", metavar="TOPIC", help="default /<robot>/cmd/ee_velocity")
    ros.add_argument("--frame", default="world",
                     help="frame of the poses and commands, the model's coordinates (default %(default)s)")
    ros.add_argument("--ros-domain", default=None, metavar="N", help="ROS domain id (default: $ROS_DOMAIN_ID, else 0)")
    ros.add_argument("--ros-node", default="", metavar="NAME", help="node name (default <robot>_policy)")
    add_foxglove_argument(st)
    add_cpu_arguments(st)
    add_zenoh_arguments(st)

    rt = sub.add_parser("router", help="run a zenoh router (default tcp/127.0.0.1:7447)")
    add_cpu_arguments(rt)
    add_zenoh_arguments(rt, mode="router")

    inf = sub.add_parser("info", help="print a running policy's model and statistics")
    inf.add_argument("--robot", default=DEFAULT_ROBOT)
    inf.add_argument("--timeout", type=float, default=2.0)
    add_zenoh_arguments(inf)

    b = sub.add_parser("bench", help="closed-loop latency at 1 kHz vs the zenoh ping-pong floor")
    b.add_argument("--out", type=Path, default=Path("bench/results"), help="directory for serve.json / serve.md")
    b.add_argument("--duration", type=float, default=30.0, help="s of each measurement (default %(default)s)")
    b.add_argument("--topology", nargs="+", choices=("peer", "router"), default=["peer", "router"],
                   help="peer: the processes linked directly; router: clients through a serve router (default both)")
    from serve.bench import add_placement_arguments   # its module is light: numpy, no zenoh
    add_placement_arguments(b)
    return p


def main(argv: list[str] | None = None) -> int:
    from contextlib import nullcontext

    from sim.process import SignalStop, stop_on_signals

    args = build_parser().parse_args(argv)
    # the nodes take SIGINT/SIGTERM in one place, first, before zenoh or any thread starts; the bench
    # keeps its own handling (it starts processes, which would inherit the blocked signals)
    nodes = args.command in ("start", "router")
    with stop_on_signals("serve") if nodes else nullcontext(SignalStop()) as stop:
        logging.basicConfig(level=logging.INFO, format="serve: %(levelname)s: %(message)s", stream=sys.stderr)
        try:
            return _dispatch(args, stop)
        except (TransportError, ValueError, OSError) as e:
            print(f"serve: error: {first_line(e)}", file=sys.stderr)
            return 2


def _dispatch(args: argparse.Namespace, stop: threading.Event) -> int:
    if args.command in ("start", "router"):
        from sim.process import cpu_wake_latency, pin_to_cpus, return_large_blocks_to_the_os

        return_large_blocks_to_the_os()
        pin_to_cpus(args.cpus)            # a bad list: ValueError, one line (main)
        with cpu_wake_latency(args.cpu_latency):    # refused: OSError, one line (main)
            return _run_node(args, stop)
    return _run_tool(args)


def _run_node(args: argparse.Namespace, stop: threading.Event) -> int:
    """``serve router`` or ``serve start``, until ``stop``."""
    if args.command == "router":
        from serve.router import run_router

        run_router(options_from_args(args), stop)
        return 0
    from serve.policy import NodeDied, PolicyError, PolicySettings, run

    limits = VelocityLimits(max_speed=args.max_speed, max_accel=args.max_accel)
    if args.max_payload <= 0 or args.max_model_bytes <= 0 or not args.swap_time_limit > 0:
        raise ValueError("--max-payload, --max-model-bytes and --swap-time-limit must be positive")
    if args.model_dir is not None and not args.model_dir.is_dir():
        raise ValueError(f"--model-dir {args.model_dir}: not a directory")
    swap = SwapSettings(max_bytes=args.max_model_bytes, time_limit=args.swap_time_limit,
                        model_dir=args.model_dir, check=not args.no_model_check)
    settings = PolicySettings(model_path=args.model, robot=args.robot, limits=limits,
                              watchdog=args.watchdog, source=args.source, max_payload=args.max_payload,
                              swap=swap)
    face = None
    if args.ros2:
        from serve.ros2_face import PolicyRosFace, PolicyRosSettings
        from sim.bus.rmw_zenoh import domain_id

        face = PolicyRosFace(PolicyRosSettings(domain=domain_id(args.ros_domain), pose_topic=args.pose_topic,
                                               cmd_topic=args.cmd_topic, frame=args.frame, node=args.ros_node),
                             args.robot)
    opts = options_from_args(args)
    views = []
    if args.foxglove is not None:
        from serve.foxglove import policy_face
        views.append(policy_face(args.foxglove, limits))
    try:
        run(settings, lambda: open_session(opts, stop), stop, face=face, views=views)
    except NodeDied as e:
        print(f"serve: fatal: {first_line(e)}", file=sys.stderr)
        return 1
    except PolicyError as e:
        print(f"serve: error: {first_line(e)}", file=sys.stderr)
        return 2
    return 0


def _run_tool(args: argparse.Namespace) -> int:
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
        from serve.bench import BenchSettings, placement_settings, run as run_bench

        settings = BenchSettings(duration=args.duration, topologies=tuple(args.topology), **placement_settings(args))
        result = run_bench(args.out, settings)
        print(json.dumps(result["summary"], indent=2))
        return 0
    raise AssertionError(args.command)


if __name__ == "__main__":
    sys.exit(main())
