"""``collect teleop``: a person drives the simulated Panda from the terminal and records episodes.

    collect teleop -o demos.mcap                  start a robot here, drive it with the keyboard
    collect teleop -o demos.mcap --gui            ... and watch it, or drag it with the mouse
    collect teleop -o demos.mcap --foxglove 8765  ... and watch/drive it from Foxglove too
    collect teleop -o demos.mcap --attach         drive and record a robot already running (``sim run``)

Keys (:data:`HELP`): ``w``/``s`` ±x, ``a``/``d`` ±y, ``r``/``f`` ±z (arrow keys for x/y), ``space``
stop, ``+``/``-`` speed, ``Enter`` start/stop an episode, ``x`` discard the open (else the last)
episode, ``p`` push the arm, ``t`` teaching mode on/off (the arm yields to the mouse while no key is
held), ``Esc`` or ``Ctrl-C`` quit (the file is finalised; an open episode is kept as aborted).

A terminal reports key presses, not releases: a held key arrives as the terminal's auto-repeat
(after a delay of 250-660 ms, then at 25-40 Hz). :class:`Keyboard` therefore keeps a first press in
force for ``first_hold`` (longer than the repeat delay, so a held key moves continuously) and, once
repeats come, for ``repeat_hold`` after each: releasing a held key stops the command within
``repeat_hold`` (0.15 s) and the arm, ramping down at the robot's acceleration bound, within 0.3 s.
A single tap moves the arm for ``first_hold``.

Every keystroke is untrusted input: at most ``READ_BYTES`` are read at a time, unknown bytes are
counted and logged (throttled), and what the keys command is bounded by the robot's own limits —
the keyboard publishes ``lfd.VelocityCommand`` (source ``keyboard``) on ``<robot>/cmd/ee_velocity``
at 100 Hz while a key is in force, and ``lfd.EpisodeControl`` on ``<robot>/episode/control``, so it
drives a robot in another process exactly as the one it starts (the same command path, limits and
``--accept-source``). The recorder (:mod:`collect.teleop_recorder`) listens there too.
"""

from __future__ import annotations

import logging
import os
import select
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence, TextIO

import numpy as np

from collect.live import IDENTITY_AXES, NOMINAL_RATE
from collect.mcap_io import RecordingError, RecordingWriter, RunMetadata
from sim.bus.boundary import DropLog
from sim.bus.limits import VelocityLimits
from sim.bus.messages import DEFAULT_ROBOT, KEYBOARD_SOURCE as SOURCE, EpisodeControl, Keys, PushRequest, VelocityCommand
from sim.bus.transport import ZenohOptions, open_session

log = logging.getLogger("collect.teleop")
READ_BYTES = 64              # per read of the terminal: a paste of a novel is read in small bites
COMMAND_RATE = 100.0         # Hz of commands while a key is in force
STATUS_RATE = 10.0           # Hz of the status line
PUSH_FORCE = 30.0            # N, the push of the ``p`` key
PUSH_DURATION = 0.3          # s
PUSH_DIRECTIONS = ((0.0, 1.0, 0.0), (0.0, -1.0, 0.0), (1.0, 0.0, 0.0), (-1.0, 0.0, 0.0))

MOVES = {"w": (1, 0, 0), "s": (-1, 0, 0), "a": (0, 1, 0), "d": (0, -1, 0), "r": (0, 0, 1), "f": (0, 0, -1),
         "up": (1, 0, 0), "down": (-1, 0, 0), "left": (0, 1, 0), "right": (0, -1, 0)}
ACTIONS = {" ": "stop", "+": "faster", "=": "faster", "-": "slower", "\n": "episode", "\r": "episode",
           "x": "discard", "p": "push", "t": "teach", "\x1b": "quit", "\x03": "quit"}
ARROWS = {b"A": "up", b"B": "down", b"C": "right", b"D": "left"}
HELP = ("keys: w/s ±x  a/d ±y  r/f ±z  arrows x/y  space stop  +/- speed  Enter episode  x discard  "
        "p push  t teach  Esc quit")


def decode_keys(buf: bytes) -> tuple[list[str], bytes, int]:
    """Terminal bytes -> (key names, bytes kept for the next read, unknown byte count).

    Names are the letters themselves, ``up``/``down``/``left``/``right`` (``ESC [ A`` and ``ESC O A``
    forms), or the :data:`ACTIONS` characters; a lone ``ESC`` at the end is kept back (it may start
    a sequence) unless the caller says the input is idle. Other escape sequences and bytes are unknown.
    """
    keys, i, unknown = [], 0, 0
    while i < len(buf):
        b = buf[i:i + 1]
        if b == b"\x1b":
            if i + 1 == len(buf):
                return keys, buf[i:], unknown          # maybe the start of an arrow: wait for more
            if buf[i + 1:i + 2] in (b"[", b"O"):
                if i + 2 == len(buf):
                    return keys, buf[i:], unknown
                code = buf[i + 2:i + 3]
                if code in ARROWS:
                    keys.append(ARROWS[code])
                    i += 3
                    continue
                j = i + 2                               # skip an unknown CSI sequence to its final byte
                while j < len(buf) and not (0x40 <= buf[j] <= 0x7E):
                    j += 1
                unknown += j + 1 - i
                i = j + 1
                continue
            keys.append("\x1b")
            i += 1
            continue
        ch = b.decode("latin-1").lower() if b.isalpha() else b.decode("latin-1")
        if ch in MOVES or ch in ACTIONS:
            keys.append(ch)
        else:
            unknown += 1
        i += 1
    return keys, b"", unknown


@dataclass
class Keyboard:
    """What the keys command (see the module doc); ``press`` and ``velocity`` take the time now (s)."""

    speed: float = 0.10                # m/s
    max_speed: float = VelocityLimits.max_speed
    first_hold: float = 0.7            # s a first press stays in force (> the terminal's repeat delay)
    repeat_hold: float = 0.15          # s each auto-repeat stays in force
    key: str | None = None
    since: float = 0.0                 # when the key went down
    last: float = 0.0                  # its latest press (or repeat)
    repeats: int = 0
    releases: list = field(default_factory=list)    # (key, held s, repeats, time of last press) not yet reported

    def press(self, name: str, now: float) -> str | None:
        """Apply one key; returns the action for the caller (``episode``, ``discard``, ``push``,
        ``teach``, ``quit``) or None."""
        if name in MOVES:
            if name == self.key and now - self.last <= self._hold():
                self.repeats += 1
            else:
                self._release()
                self.key, self.since, self.repeats = name, now, 0
            self.last = now
            return None
        action = ACTIONS.get(name)
        if action == "stop":
            self._release()
        elif action == "faster":
            self.speed = min(self.max_speed, self.speed * 1.25)
        elif action == "slower":
            self.speed = max(0.01, self.speed / 1.25)
        return action if action not in ("stop", "faster", "slower") else None

    def _hold(self) -> float:
        return self.repeat_hold if self.repeats else self.first_hold

    def _release(self) -> None:
        if self.key is not None:
            self.releases.append((self.key, self.last - self.since, self.repeats, self.last))
        self.key = None

    def velocity(self, now: float) -> np.ndarray:
        """The commanded velocity (m/s, world); zero once the key's hold has run out."""
        if self.key is not None and now - self.last > self._hold():
            self._release()
        if self.key is None:
            return np.zeros(3)
        return self.speed * np.asarray(MOVES[self.key], dtype=float)


class Terminal:
    """The controlling terminal in cbreak mode (keys one by one, no echo); restored on exit."""

    def __init__(self, fd: int):
        import termios
        import tty

        if not os.isatty(fd):
            raise RecordingError("collect teleop reads the keyboard: run it in a terminal (or tmux), "
                                 "not with its input redirected")
        self.fd = fd
        self._saved = termios.tcgetattr(fd)
        tty.setcbreak(fd)

    def read(self, timeout: float) -> bytes:
        r, _, _ = select.select([self.fd], [], [], max(0.0, timeout))
        return os.read(self.fd, READ_BYTES) if r else b""

    def restore(self) -> None:
        import termios

        termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)


class StatusLine:
    """One line redrawn in place at the bottom of the terminal; log records are printed above it (a
    logging handler). The line is cut to the terminal's width (read at each draw: a resized window is
    followed): a line that wrapped would leave a copy of its first rows on the screen at every redraw."""

    def __init__(self, out: TextIO):
        self.out, self.text = out, ""
        self.lock = threading.Lock()

    def width(self) -> int:
        try:
            return max(20, os.get_terminal_size(self.out.fileno()).columns)
        except (OSError, ValueError, AttributeError):     # not a terminal (a test's pipe): as wide as it is
            return 1 << 16

    def _fit(self, text: str) -> str:
        room = self.width() - 1                         # the last column would wrap on some terminals
        return text if len(text) <= room else text[:room - 1] + "…"

    def draw(self, text: str) -> None:
        with self.lock:
            self.text = text
            self.out.write("\r\x1b[K" + self._fit(text))
            self.out.flush()

    def say(self, line: str) -> None:
        """``line`` above the status line (it may wrap: it scrolls away), then the status line again."""
        with self.lock:
            self.out.write("\r\x1b[K" + line.replace("\r", " ") + "\n" + self._fit(self.text))
            self.out.flush()


class _StatusLog(logging.Handler):
    def __init__(self, status: StatusLine):
        super().__init__(logging.INFO)
        self.status = status
        self.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))

    def emit(self, record: logging.LogRecord) -> None:
        self.status.say(self.format(record)[:300])


def status_text(st, kb: Keyboard, teaching: bool, keys_seen: int, unknown: int) -> str:
    """The live status line (also what the tmux test reads)."""
    rec = f"REC ep {st.episode} {st.recorded_s:5.1f}s" if st.episode is not None else "idle"
    pos = "-" if st.position is None else " ".join(f"{v:+.3f}" for v in st.position)
    v = kb.velocity(time.monotonic())
    axis = next((f"{'+' if c > 0 else '-'}{'xyz'[i]}" for i, c in enumerate(v) if c), "--")
    return (f"[{rec}] done {st.complete} discarded {st.discarded} | ee {pos} m | cmd {axis} {kb.speed:.2f} m/s | "
            f"speed {st.speed:.3f} m/s | teach {'on' if teaching else 'off'} | msgs {st.messages} | "
            f"keys {keys_seen} | dropped {st.dropped + unknown}")


# ---------------------------------------------------------------- the command
@dataclass
class TeleopSummary:
    path: Path
    episodes_complete: int
    episodes_discarded: int
    episodes_aborted: int
    messages: int
    wall_time_s: float
    keys: int = 0
    interrupted: bool = False
    skipped: dict[str, int] = field(default_factory=dict)

    def describe(self) -> str:
        skipped = ", ".join(f"{v} {k}" for k, v in self.skipped.items() if v)
        return (f"{self.path}: teleop recording: {self.episodes_complete} complete episode(s)"
                + (f", {self.episodes_discarded} discarded" if self.episodes_discarded else "")
                + (f", {self.episodes_aborted} aborted" if self.episodes_aborted else "")
                + f", {self.messages} messages in {self.wall_time_s:.1f} s"
                + (f", {self.keys} keys" if self.keys else "") + (f"; skipped {skipped}" if skipped else ""))


def _run_metadata(task: str | None, every: int, seed: int, robot: str, extra: dict) -> RunMetadata:
    spec = None
    if task is not None:
        from sim.world.tasks import get_task
        spec = get_task(task)
    return RunMetadata(task=spec.name if spec else "teleop", kind=spec.kind if spec else "discrete",
                       frame_origin=(spec.origin.tolist() if spec else [0.0, 0.0, 0.0]),
                       frame_axes=(np.asarray(spec.axes).T.tolist() if spec else IDENTITY_AXES),
                       plane=spec.plane if spec else "world (x, y, z)",
                       target=(spec.to_task(spec.target).tolist() if spec else [0.0, 0.0, 0.0]),
                       rate=NOMINAL_RATE / every, seed=seed, source="teleop", robot=robot, extra=extra)


def _every(rate: float) -> int:
    every = NOMINAL_RATE / rate if rate > 0 else 0.5
    if abs(every - round(every)) > 1e-9 or every < 1:
        raise RecordingError(f"--rate {rate:g} Hz must divide the robot's {NOMINAL_RATE:g} Hz tick rate")
    return int(round(every))


def teleop(out: str | Path, *, task: str | None = None, gui: bool = False, pushes: str = "none",
           teach: bool | None = None, attach: bool = False, foxglove: tuple[str, int] | None = None,
           rate: float = 100.0, seed: int = 0, robot: str = DEFAULT_ROBOT,
           zenoh_options: ZenohOptions | None = None, keyboard: bool = True, demos: int | None = None,
           duration: float | None = None, stop: threading.Event | None = None,
           stdin: int | None = None, stdout: TextIO | None = None, cameras: Sequence = (),
           log_file: str | Path | None = None) -> TeleopSummary:
    """Record a teleoperated robot into ``out`` until quit (keyboard), ``demos`` complete episodes,
    ``duration`` s of robot time, or ``stop``. Starts the robot here unless ``attach``. ``cameras``
    (:class:`sim.world.camera.CameraSpec`) are rendered here from the robot's states and recorded. With the
    keyboard, the process's log lines are printed above the status line, or go to ``log_file``."""
    out = Path(out)
    if not out.parent.is_dir():
        raise RecordingError(f"{out}: cannot write (no directory {out.parent})")
    every = _every(rate)
    keys = Keys(robot)
    stop = stop or threading.Event()
    teach = gui if teach is None else teach
    terminal = Terminal(sys.stdin.fileno() if stdin is None else stdin) if keyboard else None
    status = StatusLine(stdout or sys.stdout) if keyboard else None
    handler = None
    if log_file is not None:        # the terminal shows the status line only
        handler = logging.FileHandler(log_file)
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    elif status is not None:        # log lines go above the status line, not through it
        handler = _StatusLog(status)
    if handler is not None:
        root = logging.getLogger()
        saved_handlers = root.handlers[:]
        root.handlers = [handler]
    t0 = time.monotonic()
    run = _run_metadata(task, every, seed, robot, {"commands": keys.cmd_ee_velocity, "episodes": keys.episode,
                                                   "controls": keys.episode_control, "pushes": pushes,
                                                   "robot": "attached" if attach else "own",
                                                   # without a task the goal is where the episodes end
                                                   "target_declared": task is not None,
                                                   "cameras": [str(c) for c in cameras]})
    interrupted = False
    kb_state = {"keys": 0, "unknown": 0}
    from collect.teleop_recorder import TeleopRecorder

    try:
        with open_session(zenoh_options, stop) as session, RecordingWriter(out, run, keys=keys) as writer:
            # the recorder listens before the robot publishes: a tool that waits for the first state and
            # then starts an episode must find it listening
            node, robot_thread, robot_error = None, None, []
            recorder = TeleopRecorder(writer, session, keys, every,
                                      teaching=lambda: node is not None and node.teaching,
                                      demos=demos, on_done=stop.set)
            view = camera = None
            try:
                if cameras:
                    from sim.faces.camera import CameraFace
                    from sim.world.camera import task_target

                    camera = CameraFace(session, keys, cameras, task_target(task), stop)
                if foxglove is not None:
                    from sim.faces.foxglove import FoxgloveSettings, LiveView, policy_info_query, task_overlay

                    ov = task_overlay(task)
                    ov.recording = lambda: recorder.recording
                    ov.info = policy_info_query(session, keys)
                    view = LiveView(session, keys, FoxgloveSettings(host=foxglove[0], port=foxglove[1]), ov)
                if attach:
                    recorder.follow()
                    if view is not None:
                        view.follow()
                    if camera is not None:
                        camera.follow()
                else:
                    faces = [recorder] + [f for f in (view, camera) if f is not None]
                    node, robot_thread = _start_robot(session, keys, task, gui, pushes, teach, seed, stop,
                                                      robot_error, faces)
                writer.log(0.0, "info", f"teleop recording ({'attached robot' if attach else 'own robot'}); {HELP}")
                if terminal is not None:
                    status.say(HELP)
                    interrupted = _keyboard_loop(terminal, status, session, keys, recorder, node, stop, kb_state)
                else:
                    while not stop.wait(0.05):
                        if duration is not None and recorder.status().t >= duration:
                            break
                        if robot_thread is not None and not robot_thread.is_alive():
                            break
            except KeyboardInterrupt:
                interrupted = True
            finally:
                interrupted = interrupted or getattr(stop, "signal", None) is not None   # a SignalStop's
                stop.set()
                if robot_thread is not None:
                    robot_thread.join(30)
                if view is not None:
                    view.close()
                if camera is not None:
                    camera.close()
                recorder.close()
            if robot_error:
                raise robot_error[0]
            summary = TeleopSummary(out, recorder.sink.complete, recorder.sink.discarded, recorder.sink.aborted,
                                    writer.message_count, time.monotonic() - t0, kb_state["keys"], interrupted,
                                    {**recorder.drops.counts(), "unknown keys": kb_state["unknown"]})
    finally:
        if terminal is not None:
            terminal.restore()
            status.out.write("\n")
            status.out.flush()
        if handler is not None:
            logging.getLogger().handlers = saved_handlers
            handler.close()
    return summary


def _start_robot(session, keys: Keys, task, gui, pushes, teach, seed, stop: threading.Event, errors: list,
                 faces: list):
    """The robot node in its own thread (it owns its PyBullet client), handing each state to ``faces``
    (:class:`sim.node.Face`); returns (node, thread)."""
    from sim.node import NodeSettings, RobotNode

    ready = threading.Event()
    holder: dict[str, Any] = {}

    def run() -> None:
        try:
            node = RobotNode(session, NodeSettings(robot=keys.robot, gui=gui, seed=seed, task=task, pushes=pushes,
                                                   teach_when_idle=teach))
            holder["node"] = node
            ready.set()
            try:
                node.run(stop, faces=faces)
            finally:
                node.world.close()
        except Exception as e:     # a robot that cannot start or dies ends the session, loudly
            errors.append(e if isinstance(e, (ValueError, RecordingError)) else
                          RecordingError(f"the robot stopped: {type(e).__name__}: {e}"))
            log.error("the robot stopped: %s", e)
            stop.set()
            ready.set()

    t = threading.Thread(target=run, name="robot", daemon=True)
    t.start()
    ready.wait(60)
    if "node" not in holder:
        t.join(5)
        raise errors[0] if errors else RecordingError("the robot did not start within 60 s")
    return holder["node"], t


def _keyboard_loop(term: Terminal, status: StatusLine, session, keys: Keys, recorder, node, stop: threading.Event,
                   counts: dict) -> bool:
    """Read keys, command, redraw; returns True if quit by Ctrl-C/Esc (the normal way out)."""
    kb = Keyboard(max_speed=VelocityLimits.max_speed)
    drops = DropLog(log, reasons=("unknown keys",))
    cmd_pub = session.declare_publisher(keys.cmd_ee_velocity)
    pending, seq, pushes = b"", 0, 0
    next_cmd = next_draw = time.monotonic()
    moving = False
    try:
        while not stop.is_set():
            now = time.monotonic()
            data = term.read(min(next_cmd, next_draw) - now)
            idle = not data
            new, pending, unknown = decode_keys(pending + data)
            if idle and pending == b"\x1b":      # a lone Esc with nothing after it
                new, pending = ["\x1b"], b""
            if unknown:
                counts["unknown"] += unknown
                drops.drop("unknown keys", f"{unknown} byte(s) that are no key of ours ({HELP})")
            now = time.monotonic()
            for name in new:
                counts["keys"] += 1
                action = kb.press(name, now)
                if action == "quit":
                    return True
                if action == "episode":
                    ctl = "stop" if recorder.recording else "start"
                    session.put(keys.episode_control, EpisodeControl(ctl).encode())
                elif action == "discard":
                    session.put(keys.episode_control, EpisodeControl("discard").encode())
                elif action == "push":
                    d = PUSH_DIRECTIONS[pushes % len(PUSH_DIRECTIONS)]
                    pushes += 1
                    session.put(keys.cmd_push, PushRequest(force=[PUSH_FORCE * c for c in d], duration=PUSH_DURATION,
                                                           label=f"key push {pushes}", source=SOURCE).encode())
                    recorder.note(f"key p: push {pushes} of {PUSH_FORCE:g} N along {d}")
                elif action == "teach":
                    if node is None:
                        status.say("teaching mode is the robot's (sim run --teach): not switchable from here")
                    else:
                        node.teach_when_idle = not node.teach_when_idle
                        recorder.note(f"key t: teaching mode {'on' if node.teach_when_idle else 'off'}")
            if now >= next_cmd:
                next_cmd = now + 1.0 / COMMAND_RATE
                v = kb.velocity(now)
                for key, held, repeats, last in kb.releases:
                    recorder.note(f"released {key} after {held:.2f} s ({repeats} repeats); last press at "
                                  f"t={recorder.status().t + (last - now):.3f} s")
                kb.releases.clear()
                if np.any(v) or moving:          # and one zero after the key runs out: stop at once
                    cmd_pub.put(VelocityCommand(t=time.time(), seq=seq, linear=v.tolist(), source=SOURCE).encode())
                    seq += 1
                moving = bool(np.any(v))
            if now >= next_draw:
                next_draw = now + 1.0 / STATUS_RATE
                teaching = node is not None and node.teach_when_idle
                status.draw(status_text(recorder.status(), kb, teaching, counts["keys"], counts["unknown"]))
        return False
    finally:
        cmd_pub.undeclare()


def record_teleop(out: str | Path, demos: int, rate: float, seed: int, gui: bool,
                  zenoh_options: ZenohOptions | None = None, robot: str = DEFAULT_ROBOT,
                  duration: float | None = None, task: str | None = None, cameras: Sequence = (),
                  stop: threading.Event | None = None):
    """Run the robot (real time, following ``<robot>/cmd/ee_velocity`` from any tool) and record
    ``demos`` episodes delimited by ``<robot>/episode`` events (or ``<robot>/episode/control``
    requests), sampling states at ``rate`` Hz: :func:`collect.teleop.teleop` without the keyboard."""
    return teleop(out, task=task, gui=gui, rate=rate, seed=seed, robot=robot, zenoh_options=zenoh_options,
                  keyboard=False, demos=demos, duration=duration, cameras=cameras, stop=stop)
