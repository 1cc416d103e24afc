"""``sim``: the simulated Panda as a zenoh node.

    sim run                              real time, 1 kHz, follows panda/cmd/ee_velocity
    sim run --lockstep --duration 10     each tick waits for the command answering its state
    sim run --pushes human --task reach  start at the task's start pose, push the arm now and then
    sim run --ros2                       also a ROS 2 node (/panda_sim) for tools on rmw_zenoh
    sim run --camera scene:320x240@15 --camera wrist:320x240@15    images on panda/camera/*/image
    sim view --connect tcp/127.0.0.1:7447 --foxglove 8765         the live view of a robot running elsewhere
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

from sim.bus.limits import VelocityLimits
from sim.bus.messages import DEFAULT_ROBOT, MAX_PAYLOAD_BYTES
from sim.bus.transport import TransportError, add_zenoh_arguments, open_session, options_from_args
from sim.errors import first_line
from sim.faces.camera import add_camera_argument
from sim.faces.foxglove import DEFAULT_HOST, DEFAULT_PORT, add_foxglove_argument, parse_endpoint
from sim.process import add_cpu_arguments


SMALL_MACHINE_CPUS = 4     # up to this many, a real-time robot started unpinned says how to pin it


def _position(text: str) -> tuple[float, float, float]:
    try:
        x, y, z = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z in metres, got {text!r}") from None
    return x, y, z


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):   # one line, not the whole usage (--help shows it)
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def build_parser() -> argparse.ArgumentParser:
    from sim.node import NodeSettings

    p = _Parser(prog="sim", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    r = sub.add_parser("run", help="run the robot as a zenoh node")
    r.add_argument("--robot", default=DEFAULT_ROBOT, help="key prefix (default %(default)s)")
    r.add_argument("--lockstep", action="store_true",
                   help="each tick waits for the command answering its state (deterministic)")
    r.add_argument("--duration", type=float, default=None, help="s of simulated time (default: until Ctrl-C)")
    r.add_argument("--rate", type=float, default=1000.0, help="control rate in Hz (default %(default)s)")
    r.add_argument("--deadline", type=float, default=0.05,
                   help="s after which a command is stale and the arm holds still (default %(default)s)")
    r.add_argument("--answer-grace", type=float, default=NodeSettings.answer_grace, metavar="S",
                   help="real time: s a tick waits past its start for the answer to its state "
                        "(default %(default)s; 0: never)")
    r.add_argument("--lockstep-timeout", type=float, default=0.5,
                   help="s a lockstep tick waits for its command (default %(default)s)")
    r.add_argument("--wait", type=float, default=30.0,
                   help="lockstep: s to wait for a subscriber to the states before ticking (default %(default)s)")
    r.add_argument("--pushes", default="none", help="push preset (none, gentle, human, rough) or schedule file")
    r.add_argument("--task", default=None, help="start at this task's start pose (e.g. reach, massage)")
    r.add_argument("--start", type=_position, default=None, metavar="X,Y,Z",
                   help="start with the end effector here (m, world; overrides --task)")
    r.add_argument("--stiffness", type=float, default=2500.0,
                   help="N/m of the Cartesian impedance (default %(default)s)")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--gui", action="store_true", help="open PyBullet's window")
    r.add_argument("--teach", action="store_true",
                   help="without a fresh command the arm is in compliant teaching mode (drag it with the "
                        "mouse in --gui) instead of holding still")
    add_foxglove_argument(r)
    add_camera_argument(r)
    add_cpu_arguments(r)
    r.add_argument("--tick-log", type=Path, default=None, metavar="FILE",
                   help="stream one row per tick (latency, command, position, push) to FILE (sim.ticklog)")
    a = r.add_argument_group("command authority (the robot's own bounds, whoever commands it)")
    a.add_argument("--max-speed", type=float, default=VelocityLimits.max_speed,
                   help="m/s of the end effector (default %(default)s)")
    a.add_argument("--max-accel", type=float, default=VelocityLimits.max_accel, help="m/s² (default %(default)s)")
    a.add_argument("--max-angular-speed", type=float, default=VelocityLimits.max_angular_speed,
                   help="rad/s (default %(default)s)")
    a.add_argument("--accept-source", action="append", default=[], metavar="NAME",
                   help="obey only commands whose source is NAME (repeatable; default: any, with a warning "
                        "when a second source appears). The name is self-declared: use --config access "
                        "control to keep others off the bus")
    a.add_argument("--max-payload", type=int, default=MAX_PAYLOAD_BYTES, metavar="BYTES",
                   help="larger commands are dropped unread (default %(default)s)")
    ros = r.add_argument_group("ROS 2 (rmw_zenoh: ros2 topic echo, rviz, teleop_twist_keyboard see and drive it)")
    ros.add_argument("--ros2", action="store_true",
                     help="also appear as a ROS 2 node: joint states, end-effector pose/twist, wrench, /tf, /clock "
                          "out; TwistStamped on /<robot>/cmd/ee_velocity and Twist on /cmd_vel in")
    ros.add_argument("--ros-domain", default=None, metavar="N",
                     help="ROS domain id (default: $ROS_DOMAIN_ID, else 0)")
    ros.add_argument("--ros-rate", type=float, default=100.0, metavar="HZ",
                     help="rate of the published ROS 2 topics (default %(default)s; lockstep: every tick)")
    ros.add_argument("--ros-node", default="", metavar="NAME", help="node name (default <robot>_sim)")
    ros.add_argument("--cmd-vel-hold", type=float, default=0.5, metavar="S",
                     help="s a /cmd_vel Twist stays in force; teleop tools send one per key press (default %(default)s)")
    add_zenoh_arguments(r)
    v = sub.add_parser("view", help="the live view of a running robot, in a process of its own that takes only "
                                    "idle CPU (Foxglove's WebSocket protocol)")
    v.add_argument("--robot", default=DEFAULT_ROBOT, help="key prefix (default %(default)s)")
    v.add_argument("--foxglove", type=parse_endpoint, default=(DEFAULT_HOST, DEFAULT_PORT), metavar="[HOST:]PORT",
                   help="where the view listens (default %s:%d)" % (DEFAULT_HOST, DEFAULT_PORT))
    v.add_argument("--task", default=None, help="draw this task's target and reference path (e.g. reach, massage)")
    v.add_argument("--max-speed", type=float, default=VelocityLimits.max_speed,
                   help="m/s: Teleop panel twists are bounded here too (default %(default)s)")
    add_cpu_arguments(v, latency=False)
    add_zenoh_arguments(v)
    return p


def main(argv: list[str] | None = None) -> int:
    from sim.process import stop_on_signals

    args = build_parser().parse_args(argv)
    with stop_on_signals("sim") as stop:       # first: before zenoh or any thread starts
        return _view(args, stop) if args.command == "view" else _run(args, stop)


def _view(args: argparse.Namespace, stop: threading.Event) -> int:
    """``sim view``: the whole process in the idle class (before zenoh's threads start, so they are too),
    so any waking thread of the robot or the policy preempts it at once; in the robot's process a view
    cannot give way like this (its thread would hold the GIL the tick needs: ``sim.process``)."""
    logging.basicConfig(level=logging.INFO, format="sim view: %(levelname)s: %(message)s", stream=sys.stderr)
    from sim.bus.messages import Keys
    from sim.faces.foxglove import FaceError, task_overlay, watch_robot
    from sim.process import pin_to_cpus, take_only_idle_cpu

    try:
        limits = VelocityLimits(max_speed=args.max_speed)
        overlay = task_overlay(args.task)
        logging.getLogger("sim.view").info("scheduling class: %s", take_only_idle_cpu())
        pin_to_cpus(args.cpus)            # after giving way, which takes every core back
    except (ValueError, KeyError) as e:
        print(f"sim view: error: {first_line(e)}", file=sys.stderr)
        return 2
    try:
        with open_session(options_from_args(args), stop) as session:
            stats = watch_robot(session, Keys(args.robot), args.foxglove, overlay, limits, stop)
    except (TransportError, FaceError, OSError) as e:
        print(f"sim view: error: {first_line(e)}", file=sys.stderr)
        return 2
    print(json.dumps(stats), file=sys.stderr)
    return 0


def _run(args: argparse.Namespace, stop: threading.Event) -> int:
    logging.basicConfig(level=logging.INFO, format="sim: %(levelname)s: %(message)s", stream=sys.stderr)
    from sim.faces import FaceDied
    from sim.faces.camera import CameraError
    from sim.node import NodeSettings, run_node
    from sim.process import cpu_wake_latency, pin_to_cpus, return_large_blocks_to_the_os

    return_large_blocks_to_the_os()
    try:
        pin_to_cpus(args.cpus)
    except ValueError as e:
        print(f"sim: error: {first_line(e)}", file=sys.stderr)
        return 2
    cpus = sorted(os.sched_getaffinity(0))
    if (args.cpus is None or args.cpu_latency is None) and not args.lockstep and 2 <= len(cpus) <= SMALL_MACHINE_CPUS:
        logging.getLogger("sim").info("%d CPUs: give the robot a core of its own and keep the CPUs awake (--cpus %d "
                                      "--cpu-latency 0 here, --cpus %d --cpu-latency 0 on serve start) and the 1 kHz "
                                      "loop stays on time (README: 1 kHz on a small machine)",
                                      len(cpus), cpus[0], cpus[1])
    if not args.rate > 0:
        print("sim: error: --rate must be positive", file=sys.stderr)
        return 2
    if not args.max_payload > 0:
        print("sim: error: --max-payload must be positive", file=sys.stderr)
        return 2
    try:
        limits = VelocityLimits(max_speed=args.max_speed, max_accel=args.max_accel,
                                max_angular_speed=args.max_angular_speed)
    except ValueError as e:
        print(f"sim: error: {first_line(e)}", file=sys.stderr)
        return 2
    ros = None
    if args.ros2:
        from sim.bus.rmw_zenoh import domain_id
        from sim.faces.ros2 import Ros2Settings, robot_ros_face

        try:
            ros = Ros2Settings(domain=domain_id(args.ros_domain), rate=args.ros_rate, node=args.ros_node,
                               cmd_vel_hold=args.cmd_vel_hold)
        except ValueError as e:
            print(f"sim: error: {first_line(e)}", file=sys.stderr)
            return 2
    settings = NodeSettings(robot=args.robot, lockstep=args.lockstep, duration=args.duration,
                            dt=1.0 / args.rate, deadline=args.deadline, lockstep_timeout=args.lockstep_timeout,
                            answer_grace=args.answer_grace,
                            wait_for_subscriber=args.wait,
                            pushes=args.pushes, task=args.task, start_position=args.start, seed=args.seed,
                            stiffness=args.stiffness,
                            gui=args.gui, tick_log=args.tick_log, limits=limits,
                            accept_sources=tuple(args.accept_source), max_payload=args.max_payload,
                            teach_when_idle=args.teach)
    faces = [] if ros is None else [robot_ros_face(ros)]
    if args.camera:
        from sim.faces.camera import camera_face, check_unique
        from sim.world.camera import CameraSpecError, task_target

        try:
            check_unique(args.camera)
            target = task_target(args.task)
        except (CameraSpecError, ValueError) as e:
            print(f"sim: error: {first_line(e)}", file=sys.stderr)
            return 2
        faces.append(camera_face(args.camera, target))
    if args.foxglove is not None:
        from sim.faces.foxglove import robot_face, task_overlay
        faces.append(robot_face(args.foxglove, task_overlay(args.task), limits))
    opts = options_from_args(args)
    try:
        with cpu_wake_latency(args.cpu_latency):
            stats = run_node(settings, lambda: open_session(opts, stop), stop, faces)
    except (TransportError, ValueError, OSError, KeyError) as e:
        msg = e.args[0] if isinstance(e, KeyError) and e.args else first_line(e)
        print(f"sim: error: {msg}", file=sys.stderr)
        return 2
    except CameraError as e:           # the camera process could not start
        print(f"sim: error: {first_line(e)}", file=sys.stderr)
        return 2
    except FaceDied as e:              # a face whose worker kept dying stopped the robot
        print(f"sim: fatal: {first_line(e)}", file=sys.stderr)
        return 1
    summary = {k: stats[k] for k in ("ticks", "commands", "malformed", "dropped", "sources", "late", "lost",
                                      "timeouts", "holds", "overruns", "latency_ms", "final_position", "cpu_s",
                                      "wall_s", "tick_cpu_us", "ros2", "foxglove", "cameras")
               if k in stats}
    print(json.dumps(summary), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
