"""The ``collect`` command: record, info, repair, export. A thin layer over the library functions.

Every user mistake (a bad file, an unknown task, a bad option) ends as one line on stderr and exit
status 2; Ctrl-C and SIGTERM during ``collect record`` finalise a valid file with the episodes
finished so far.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys
import threading
from contextlib import nullcontext
from pathlib import Path

# One BLAS thread unless the user asked for more. OpenBLAS reads this once, when numpy is first imported (by
# the imports below): the matrices here are small and the machine is shared with the 1 kHz loop.
os.environ.setdefault("OMP_NUM_THREADS", "1")

from collect.mcap_io import RecordingError
from sim.errors import first_line
from sim.faces.camera import CameraError
from sim.process import SignalStop, add_cpu_arguments, stop_on_signals

EXIT_USAGE = 2
INTERRUPTED = 130


class UsageError(Exception):
    """A malformed command line (message: one line)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line (argparse prints the usage too; --help shows it)
        raise UsageError(f"{self.prog}: {message} (see --help)")


def build_parser() -> argparse.ArgumentParser:
    from sim.bus.transport import add_zenoh_arguments
    from sim.faces.camera import add_camera_argument

    p = _Parser(prog="collect", description="Record kinesthetic demonstrations of the "
                                "simulated Panda into MCAP (opens in Foxglove), inspect, repair and export them.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    r = sub.add_parser("record", help="record demonstrations into an MCAP file",
                       description="Kinesthetic teaching: a scripted human-like hand moves the compliant arm "
                       "along the task; what the arm did and the hand's force are recorded. "
                       "--task teleop records while the arm follows velocity commands from zenoh; "
                       "--from-zenoh records live zenoh traffic.")
    r.add_argument("--task", help="reach | lasa:<Shape> | massage | ... | teleop")
    r.add_argument("--demos", type=int, default=7, help="number of demonstrations (default 7)")
    r.add_argument("-o", "--out", type=Path, default=Path("run.mcap"), help="output .mcap file (default run.mcap)")
    r.add_argument("--overwrite", action="store_true", help="replace the output file if it exists")
    r.add_argument("--seed", type=int, default=0, help="seed of the teacher's variability and the pushes")
    r.add_argument("--rate", type=float, default=100.0, help="sampling rate in Hz (divides 1000; default 100)")
    r.add_argument("--gui", action="store_true", help="open PyBullet's window (watch, or drag the arm)")
    r.add_argument("--pushes", default="none", help="push preset (none, gentle, human, rough) or schedule file")
    r.add_argument("--quiet", action="store_true", help="no progress lines")
    r.add_argument("--from-zenoh", metavar="KEYEXPR", dest="from_zenoh",
                   help="record live zenoh traffic on KEYEXPR instead (e.g. 'panda/**')")
    r.add_argument("--duration", type=float, default=None, metavar="S",
                   help="with --from-zenoh: stop after S seconds (default: until Ctrl-C)")
    add_camera_argument(r)
    add_zenoh_arguments(r)

    t = sub.add_parser("teleop", help="drive the simulated Panda from the keyboard (or Foxglove, or the mouse) "
                                      "and record episodes",
                       description="Keyboard teleoperation in the terminal, recorded into an MCAP file. "
                       "Keys: w/s ±x, a/d ±y, r/f ±z (arrows for x/y), space stop, +/- speed, Enter start/stop an "
                       "episode, x discard the open (else the last) episode, p push the arm, t teaching mode, "
                       "Esc or Ctrl-C quit (the file is finalised). Starts its own robot unless --attach.")
    t.add_argument("-o", "--out", type=Path, default=Path("teleop.mcap"),
                   help="output .mcap file (default teleop.mcap)")
    t.add_argument("--overwrite", action="store_true", help="replace the output file if it exists")
    t.add_argument("--task", default=None, help="start at this task's start pose, draw its target and path "
                                                "(reach, lasa:<Shape>, massage, wipe); episodes are of this task")
    t.add_argument("--gui", action="store_true", help="open PyBullet's window: watch the arm, drag it with the mouse "
                                                      "(teaching mode while no key is held)")
    t.add_argument("--teach", action=argparse.BooleanOptionalAction, default=None,
                   help="teaching mode while no key is held (default: on with --gui)")
    t.add_argument("--pushes", default="none", help="push preset (none, gentle, human, rough) or schedule file")
    t.add_argument("--attach", action="store_true",
                   help="drive and record a robot already running (sim run) instead of starting one")
    t.add_argument("--rate", type=float, default=100.0, help="sampling rate in Hz (divides 1000; default 100)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--robot", default="panda", help="key prefix (default panda)")
    t.add_argument("--log-file", type=Path, default=None, metavar="FILE",
                   help="write the log lines to FILE instead of above the status line")
    from sim.faces.foxglove import add_foxglove_argument
    add_foxglove_argument(t)
    add_camera_argument(t)
    add_cpu_arguments(t)              # the robot started here ticks in this process
    add_zenoh_arguments(t)

    i = sub.add_parser("info", help="episodes, durations, rates, gaps, topics and run metadata of a recording")
    i.add_argument("file", type=Path)
    i.add_argument("--json", action="store_true", help="print the summary as JSON")

    rp = sub.add_parser("repair", help="salvage the intact part of a truncated recording")
    rp.add_argument("file", type=Path)
    rp.add_argument("-o", "--out", type=Path, required=True)

    e = sub.add_parser("export", help="complete episodes as demonstrations (.npz that learn fit reads), "
                                      "the whole recording as a ROS 2 bag (--format ros2), or a LeRobot dataset "
                                      "(--format lerobot)")
    e.add_argument("file", type=Path)
    e.add_argument("-o", "--out", type=Path, required=True,
                   help="the .npz file, or the new bag or dataset directory")
    e.add_argument("--format", choices=("npz", "ros2", "lerobot"), default="npz",
                   help="npz: demonstrations in the task frame (default); ros2: a rosbag2 directory (MCAP, CDR) "
                        "of every channel with a standard ROS 2 type, for ros2 bag play and Foxglove; lerobot: a "
                        "LeRobot dataset (v3.0: parquet frames, MP4 per camera) for LeRobot's training scripts")
    e.add_argument("--include-aborted", action="store_true",
                   help="also export aborted episodes (e.g. the one a killed recording ended in)")
    lr = e.add_argument_group("--format lerobot")
    lr.add_argument("--fps", type=int, default=30, help="frames per second of the dataset (default %(default)s)")
    lr.add_argument("--task", default=None, metavar="TEXT",
                    help="the task string of every episode (default: the recording's task name)")
    lr.add_argument("--action", choices=("auto", "command", "measured"), default="auto",
                    help="action = the commanded end-effector twist (command) or the arm's measured one "
                         "(measured); auto: command when the recording holds commands (default)")
    lr.add_argument("--vcodec", choices=("av1", "h264"), default="av1",
                    help="video codec (default av1, what LeRobot writes)")
    lr.add_argument("--overwrite", action="store_true", help="replace the dataset directory if it exists")
    rp2 = sub.add_parser("replay", help="send an episode's recorded commands to a robot again and compare the paths",
                         description="Replays an episode's recorded commands (kinesthetic recordings: the measured "
                         "twist) through the robot's command path and limits, on a robot started here at the "
                         "episode's start, or on a running one (--attach, driven to the start first); prints the "
                         "replayed vs recorded end-effector path distance.")
    rp2.add_argument("file", type=Path)
    rp2.add_argument("--episode", type=int, default=None, help="episode index (default: the first complete one)")
    rp2.add_argument("--speed", type=float, default=1.0, help="time scale: 2 = twice as fast (default 1)")
    rp2.add_argument("--attach", action="store_true", help="replay on a robot already running (sim run)")
    rp2.add_argument("-o", "--out", type=Path, default=None, help="also record the replay to this .mcap")
    rp2.add_argument("--robot", default=None, help="key prefix (default: the recording's robot)")
    add_cpu_arguments(rp2)
    add_zenoh_arguments(rp2)
    return p


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except UsageError as e:
        print(f"collect: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    # record and teleop take SIGINT/SIGTERM in one place, first, before zenoh or any thread starts:
    # the stop event ends them at a safe point and the file is finalised
    long_running = args.command in ("record", "teleop")
    with stop_on_signals(f"collect {args.command}") if long_running else nullcontext(SignalStop()) as stop:
        return _run(args, stop)


def _run(args: argparse.Namespace, stop: threading.Event) -> int:
    try:
        if args.command in ("record", "teleop"):
            _refuse_to_replace(args.out, args.overwrite)
            return {"record": _record, "teleop": _teleop}[args.command](args, stop)
        return {"info": _info, "repair": _repair, "export": _export, "replay": _replay}[args.command](args)
    except (RecordingError, ValueError, OSError, CameraError) as e:
        # RecordingError, the sim's ValueErrors (unknown task, bad push file) and the zenoh
        # TransportError all carry a one-line message that names the file or option.
        msg = first_line(e)
        print(f"collect {args.command}: error: {msg}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"collect {args.command}: interrupted", file=sys.stderr)
        return INTERRUPTED


def _refuse_to_replace(out: Path, overwrite: bool) -> None:
    # a recording is hours of someone's teaching: never replaced by a re-run unless asked
    if out.exists() and not overwrite:
        kind = "a directory" if out.is_dir() else f"{out.stat().st_size} bytes"
        raise RecordingError(f"{out}: already exists ({kind}); choose another -o or pass --overwrite")


def _record(args: argparse.Namespace, stop: threading.Event) -> int:
    import logging

    from sim.bus.transport import TransportError, options_from_args

    logging.basicConfig(level=logging.INFO, format="collect: %(levelname)s: %(message)s")

    if args.from_zenoh is None and not args.task:
        raise ValueError("--task is required (or --from-zenoh KEYEXPR)")
    if args.duration is not None and not args.duration > 0:
        raise ValueError(f"--duration must be > 0, got {args.duration}")
    if args.demos < 1:
        raise ValueError(f"--demos must be at least 1, got {args.demos}")
    if args.camera and args.from_zenoh is not None:
        raise ValueError("--from-zenoh records the cameras it finds on the bus (sim run --camera ...); "
                         "--camera renders for --task")
    _check_cameras(args.camera)
    if args.from_zenoh is not None or args.task == "teleop":
        from sim.process import return_large_blocks_to_the_os

        return_large_blocks_to_the_os()
        try:
            zenoh_options = options_from_args(args)
            if args.from_zenoh is not None:
                from collect.live import record_from_zenoh

                summary = record_from_zenoh(args.from_zenoh, args.out, args.duration, zenoh_options, stop=stop)
            else:
                from collect.teleop import record_teleop

                summary = record_teleop(args.out, args.demos, args.rate, args.seed, args.gui, zenoh_options,
                                        cameras=args.camera, stop=stop)
        except TransportError as e:
            raise RecordingError(str(e)) from None
    else:
        from collect.record import record
        summary = record(args.task, args.demos, args.out, seed=args.seed, rate=args.rate, gui=args.gui,
                         pushes=args.pushes, progress=not args.quiet, cameras=args.camera,
                         stop=stop)
    text = summary.describe() if hasattr(summary, "describe") else str(summary)
    print(text)
    return INTERRUPTED if getattr(summary, "interrupted", False) else 0


def _teleop(args: argparse.Namespace, stop: threading.Event) -> int:
    import logging

    from collect.teleop import teleop
    from sim.bus.transport import TransportError, options_from_args
    from sim.process import cpu_wake_latency, pin_to_cpus

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    _check_cameras(args.camera)
    pin_to_cpus(args.cpus)                 # a bad list: ValueError, one line (_run)
    with cpu_wake_latency(args.cpu_latency), _transport_errors(TransportError):   # refused: OSError, one line
        summary = teleop(args.out, task=args.task, gui=args.gui, pushes=args.pushes, teach=args.teach,
                         attach=args.attach, foxglove=args.foxglove, rate=args.rate, seed=args.seed,
                         robot=args.robot, zenoh_options=options_from_args(args), cameras=args.camera,
                         stop=stop, log_file=args.log_file)
    print(summary.describe())
    return 0


class _Stop(KeyboardInterrupt):
    """SIGTERM, turned into the same path as Ctrl-C (collect replay): finalise the file, then exit."""


def _raise_stop(signum, frame) -> None:
    raise _Stop()


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextlib.contextmanager
def _sigterm_interrupts():
    """SIGTERM becomes the Ctrl-C path (finalise the file, then exit) while the block runs (collect replay;
    record and teleop take both signals through :func:`sim.process.stop_on_signals` instead)."""
    previous = signal.signal(signal.SIGTERM, _raise_stop) if _main_thread() else None
    try:
        yield
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def _transport_errors(kind):
    try:
        yield
    except kind as e:          # a zenoh configuration or session problem: one line like every other
        raise RecordingError(str(e)) from None


def _check_cameras(cameras) -> None:
    from sim.faces.camera import check_unique
    check_unique(cameras)           # CameraSpecError: a ValueError, one line


def _info(args: argparse.Namespace) -> int:
    from collect.info import format_info, info
    d = info(args.file)
    print(json.dumps(d, indent=2) if args.json else format_info(d))
    return 0


def _repair(args: argparse.Namespace) -> int:
    from collect.repair import repair
    print(repair(args.file, args.out).summary())
    return 0


def _replay(args: argparse.Namespace) -> int:
    import logging

    from collect.replay import replay
    from sim.bus.transport import TransportError, options_from_args
    from sim.process import cpu_wake_latency, pin_to_cpus

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    pin_to_cpus(args.cpus)
    with _sigterm_interrupts(), cpu_wake_latency(args.cpu_latency), _transport_errors(TransportError):
        summary = replay(args.file, args.episode, args.speed, attach=args.attach, record=args.out,
                         zenoh_options=options_from_args(args), robot=args.robot)
    print(summary.describe())
    return 0


def _export(args: argparse.Namespace) -> int:
    if args.format == "lerobot":
        from collect.lerobot import export_lerobot
        res = export_lerobot(args.file, args.out, fps=args.fps, task=args.task, include_aborted=args.include_aborted,
                             action=args.action, vcodec=args.vcodec, overwrite=args.overwrite,
                             progress=lambda line: print(f"export: {line}", file=sys.stderr, flush=True))
        for line in res.notes:
            print(f"note: {line}", file=sys.stderr)
        if res.skipped:
            print(f"note: {args.file}: skipped {'; '.join(res.skipped)}", file=sys.stderr)
        print(res.summary())
        return 0
    if args.format == "ros2":
        from collect.ros2bag import export_ros2
        print(export_ros2(args.file, args.out).summary())
        return 0
    from collect.export import export_npz
    demos = export_npz(args.file, args.out, include_aborted=args.include_aborted)
    if demos.skipped_note():
        print(f"note: {demos.skipped_note()}", file=sys.stderr)
    n = [len(t) for t in demos.t]
    print(f"{args.out}: {len(n)} demos ({demos.kind}, task {demos.meta['task']}, {demos.x[0].shape[1]}-D task frame, "
          f"metres), {min(n)}..{max(n)} samples, episodes {demos.episodes}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
