"""``sim run``: the simulated Panda as a zenoh node.

Each control tick (1 kHz) the node

1. takes the newest end-effector velocity command from ``<robot>/cmd/ee_velocity`` — from any
   publisher: the policy, a teleoperation tool — unless it is older than ``deadline``, in which case
   the arm holds still where it is (desired pose := measured pose, zero velocity);
2. applies the scripted push of this instant (``--pushes``) and publishes it on
   ``<robot>/wrench/external``;
3. computes the Cartesian impedance torques, steps physics, and publishes ``<robot>/state``
   (time, ``seq``, joints, end-effector pose and twist).

Its cost is what physics costs plus little: one read of the arm a tick (the state it publishes is the
next control's input), the control law one matrix product (:mod:`sim.world.control`), the state encoded
by msgspec. ``tick_cpu_us`` reports the thread CPU of the stages publish, control and physics (sampled,
:mod:`sim.stagecpu`); while the loop runs the interpreter hands the GIL over within 0.1 ms
(:class:`~sim.pacer.HotLoopGil`), so a face's thread never holds the tick or the answer's callback up.

Two clocks:

- **real time** (default): ticks are paced to the wall clock; a command answering state ``n``
  normally arrives during the sleep before tick ``n+1``, and tick ``n+1`` waits for it at most
  ``answer_grace`` past its start (its work takes a fraction of the period, so the rate holds). Late or
  lost commands are tolerated: the previous command stays in force until its deadline. Command age is
  measured on the wall clock.
- **lockstep** (``--lockstep``): after publishing state ``n`` the tick waits (up to ``lockstep_timeout``,
  re-publishing the state now and then in case it was dropped) for the command carrying ``seq n``.
  Physics then only depends on the commands, never on scheduling: deterministic, for tests and
  benchmarks. Command age is measured in simulation time.

Command authority (DESIGN §6): whatever publishes on the command key, the robot bounds what it
applies with its own speed and acceleration limits (:mod:`sim.bus.limits`, the policy's defaults), can be
told which ``source`` names it obeys (``accept_sources``; the name is self-declared — access control
proper is zenoh's, ``--config``), and warns when a second source appears.

zenoh callbacks only enqueue (a size-capped, bounded :class:`~sim.bus.boundary.Inbox`): decoding and
control happen in the tick loop (DESIGN §5); every refused command is counted and logged, throttled.
Teleoperation (issue 8): ``teach_when_idle`` puts the arm in gravity-compensated teaching mode
(:class:`~sim.world.control.TeachingController`) whenever no fresh command is in force, so a person can
drag it (PyBullet's mouse picking with ``--gui``); a command takes over again from where the arm was
left. ``<robot>/cmd/push`` (``lfd.PushRequest``, bounded when decoded) applies a push now, on top of
the scripted ones.

Faces (:class:`Face`) are adapters at the edge — a Foxglove live view, the ROS 2 node of
:mod:`sim.faces.ros2` (``sim run --ros2``), a recorder: each gets every state as it is published
through ``on_tick``, in the tick thread, and must only hand it over (O(1)), doing its work in its own
threads; commands it takes in come back through the command key above, like any other.
A liveliness token ``<robot>/alive`` says the robot is up. ``tick_log`` streams one row per tick to
disk (:mod:`sim.ticklog`) — what the benchmark and the tests read. Every per-tick table is bounded:
an answer counts if it arrives within ``ANSWER_HORIZON`` ticks of its state, later ones are lost.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np
import zenoh

from sim.bus.boundary import DropLog, Inbox, NameBook
from sim.bus.limits import VelocityLimiter, VelocityLimits
from sim.bus.messages import (MAX_PAYLOAD_BYTES, SAMPLED_STATE_EVERY, TELEOP_SOURCES, Keys, MessageError,
                              PushRequest, VelocityCommand, WrenchStamped)
from sim.bus.transport import json_encoding
from sim.faces import Face, FaceDied, FaceFactory
from sim.pacer import HotLoopGil, Pacer
from sim.stagecpu import StageCpu
from sim.ticklog import TickLogWriter

if TYPE_CHECKING:
    from sim.world.panda import PandaReading

log = logging.getLogger("sim.node")
ANSWER_HORIZON = 1024        # ticks an answer may take before its state counts as lost
LATENCY_WINDOW = 1 << 16     # latest latencies kept for the percentiles
_ZERO3 = (0.0, 0.0, 0.0)
TICK_STAGES = ("publish", "control", "physics", "log")     # what tick_cpu_us reports (see RobotNode.run)
PUBLISH, CONTROL, PHYSICS, LOG = range(4)
_NO_FORCE = np.zeros(3)
_NO_FORCE.flags.writeable = False


@dataclass(frozen=True)
class NodeSettings:
    robot: str = "panda"
    lockstep: bool = False
    duration: float | None = None          # s of simulation time; None: until stopped
    dt: float = 1e-3                       # control and physics period (s)
    deadline: float = 0.05                 # s after which a command no longer counts: hold still
    # real time: a tick whose answer has not arrived when it starts waits up to this long for it
    # (the control and physics of a tick take ~0.2 ms of its 1 ms; the period itself never stretches)
    answer_grace: float = 3e-4
    lockstep_timeout: float = 0.5          # s (wall) a lockstep tick waits for its command
    lockstep_republish: float = 0.05       # s (wall) between re-publications of an unanswered state
    wait_for_subscriber: float = 30.0      # s (wall) lockstep waits for someone to listen to states
    pushes: str = "none"                   # preset name or schedule file
    task: str | None = None                # start at this task's start pose
    start_position: tuple[float, float, float] | None = None   # or here (m, world); overrides task
    # N/m of the impedance: the controller's default (1000, compliant for teaching) lags ~5 mm behind a
    # 0.16 m/s loop of 3 cm curvature radius; 2500 halves that, and a 30 N push still moves the arm ~1 cm
    stiffness: float | None = 2500.0
    seed: int = 0
    gui: bool = False
    tick_log: Path | None = None
    limits: VelocityLimits = VelocityLimits()    # the robot's own bounds, whoever commands
    accept_sources: tuple[str, ...] = ()         # obey only these command sources (empty: any)
    max_payload: int = MAX_PAYLOAD_BYTES         # bytes; larger commands are dropped unread
    teach_when_idle: bool = False                # no fresh command: compliant teaching mode, not a stiff hold


@dataclass
class _Command:
    cmd: VelocityCommand
    arrived_wall: float
    arrived_sim: float


class _Book:
    """What was sent when, to match commands to the states they answer: rings of ``ANSWER_HORIZON``
    ticks (bounded memory on endless runs) and running latency statistics."""

    def __init__(self, horizon: int = ANSWER_HORIZON):
        self.horizon = horizon
        self._seq = [-1] * horizon
        self._wall = [0.0] * horizon
        self._t = [0.0] * horizon
        self._latency = [np.nan] * horizon
        self._recent = np.full(LATENCY_WINDOW, np.nan)  # s, of the latest finalised ticks (a ring)
        self._answered = 0                               # finalised ticks with an answer
        self.finalised = self.lost = 0
        self.max_latency = 0.0

    def sent(self, seq: int, t: float) -> float:
        i = seq % self.horizon
        if self._seq[i] >= 0:
            self.finalise(self._seq[i])
        wall = time.perf_counter()
        self._seq[i], self._wall[i], self._t[i], self._latency[i] = seq, wall, t, np.nan
        return wall

    def answers(self, cmd: VelocityCommand) -> bool:
        i = cmd.seq % self.horizon
        return self._seq[i] == cmd.seq and abs(self._t[i] - cmd.t) < 1e-9

    def answered(self, seq: int) -> bool:
        i = seq % self.horizon
        return self._seq[i] == seq and self._latency[i] == self._latency[i]     # not NaN

    def note_answer(self, seq: int, arrived: float) -> None:
        if not self.answered(seq):           # else a duplicate (answer to a re-published state)
            i = seq % self.horizon
            self._latency[i] = arrived - self._wall[i]

    def latency_of(self, seq: int) -> float:
        i = seq % self.horizon
        return self._latency[i] if self._seq[i] == seq else np.nan

    def finalise(self, seq: int) -> float:
        """Count tick ``seq`` into the statistics (once, when it leaves the ring or the run ends)."""
        i = seq % self.horizon
        lat = self._latency[i]
        self._seq[i] = -1
        self.finalised += 1
        if lat == lat:
            self._recent[self._answered % LATENCY_WINDOW] = lat
            self._answered += 1
            self.max_latency = max(self.max_latency, lat)
        else:
            self.lost += 1
        return lat

    def finalise_all(self) -> None:
        for seq in sorted(s for s in self._seq if s >= 0):
            self.finalise(seq)

    def latency_ms(self) -> dict:
        """Percentiles over the latest ``LATENCY_WINDOW`` answered ticks; max and n over the whole run."""
        if not self._answered:
            return {"p50": None, "p99": None, "max": None, "n": 0}
        ms = 1e3 * self._recent[:min(self._answered, LATENCY_WINDOW)]
        return {"p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99)),
                "max": 1e3 * self.max_latency, "n": self._answered, "window": int(ms.size)}


class _RowQueue:
    """Tick-log rows wait ``ANSWER_HORIZON`` ticks for their answer's latency, then go to disk."""

    def __init__(self, writer: TickLogWriter, book: _Book):
        self.writer, self.book = writer, book
        self.rows: deque = deque()

    def add(self, seq: int, row: tuple) -> None:
        self.rows.append((seq, row))
        if len(self.rows) >= self.book.horizon:      # the oldest is still in the book's ring
            self._write_one()

    def _write_one(self) -> None:
        seq, row = self.rows.popleft()
        self.writer.append(row + (self.book.latency_of(seq),))

    def drain(self) -> None:
        """Write every waiting row with the latency its answer has now (before the book forgets the ticks)."""
        while self.rows:
            self._write_one()

    def close(self, stats: dict) -> None:
        self.drain()
        self.writer.close(stats)


class RobotNode:
    """The robot on an open zenoh session. ``run(stop)`` ticks until the duration or ``stop``."""

    def __init__(self, session: zenoh.Session, settings: NodeSettings):
        from sim.world.control import CartesianImpedanceController, TeachingController
        from sim.world.pushes import LivePushes, schedule
        from sim.world.scene import World

        self.session, self.settings = session, settings
        self.keys = Keys(settings.robot)
        self.world = World(gui=settings.gui, dt=settings.dt, seed=settings.seed, realtime=False)
        self.panda = self.world.panda
        start, plane_axes = self._start()
        if start is not None:
            self.panda.reset_to_ee(start)
        if settings.gui:
            self._decorate()
        self.controller = (CartesianImpedanceController(self.panda) if settings.stiffness is None else
                           CartesianImpedanceController(self.panda, stiffness=settings.stiffness))
        horizon = settings.duration if settings.duration is not None else 24 * 3600.0
        self.pushes = schedule(settings.pushes, horizon, seed=settings.seed, plane_axes=plane_axes)
        self.limiter = VelocityLimiter(settings.limits)
        self.drops = DropLog(log)
        self._inbox = Inbox(self.drops, max_bytes=settings.max_payload)
        self.live_pushes = LivePushes()
        self._push_inbox = Inbox(self.drops, max_bytes=4096, capacity=16, budget=64 * 1024)
        self.teach_when_idle = settings.teach_when_idle     # a face may toggle it while running
        self.teaching = False                               # this tick: the arm yields to the hand
        self._teacher = TeachingController(self.panda)
        self.sources = NameBook()
        self._stall_told = False                            # a teleop stall said since the stream last stopped
        self.stats = {"ticks": 0, "commands": 0, "malformed": 0, "late": 0, "lost": 0,
                      "timeouts": 0, "holds": 0, "overruns": 0, "sources": self.sources.counts}

    def _start(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        """Start position (None: the ready posture) and the task plane the pushes lie in."""
        s = self.settings
        position, plane = None, None
        if s.task is not None:
            from sim.world.tasks import get_task

            task = get_task(s.task)
            position = np.asarray(task.start_poses(1, self.world.rng)[0], dtype=float)
            plane = task.plane_axes
        if s.start_position is not None:
            position = np.asarray(s.start_position, dtype=float)
        return position, plane

    def _decorate(self) -> None:
        """GUI: the task's target and reference path, and where to grab the arm."""
        if self.settings.task is not None:
            from sim.world.tasks import get_task

            task = get_task(self.settings.task)
            self.world.set_marker("target", task.target, 0.015, (0.9, 0.15, 0.15, 0.9))
            self.world.draw_path(task.demo_paths(1, np.random.default_rng(self.settings.seed))[0][1])
        # the hand, 6 cm above the grasp point (between the fingers a click hits the table behind)
        at = self.world.screen_point(self.panda.ee_pose()[0] + [0.0, 0.0, 0.06])
        log.info("PyBullet window: the gripper is at pixel %s; %s", at,
                 "drag it with the left mouse button (teaching mode while no command comes)"
                 if self.settings.teach_when_idle else "ctrl + mouse moves the camera")

    # ------------------------------------------------------------------ inbox
    def _take(self, arrived: float, sample: zenoh.Sample, book: _Book) -> _Command | None:
        """Decode one queued command, check its source, note its latency if it answers a state we sent."""
        key = self.keys.cmd_ee_velocity
        try:
            cmd = VelocityCommand.decode(sample.payload.to_bytes(), key, self.settings.max_payload)
        except MessageError as e:
            self.drops.drop("malformed", str(e))
            return None
        accept = self.settings.accept_sources
        if accept and cmd.source not in accept:
            self.drops.drop("source", f"{key}: a command from source {cmd.source!r}, which this robot does not "
                                      f"accept (--accept-source {' '.join(accept)})")
            return None
        self.stats["commands"] += 1
        if self.sources.note(cmd.source) and len(self.sources.counts) > 1 and not accept:
            log.warning("%s: commands from a further source %r (also from %s): the robot follows the latest; "
                        "pass --accept-source to obey one", key, cmd.source,
                        ", ".join(repr(n) for n in self.sources.counts if n != cmd.source))
        if book.answers(cmd):
            book.note_answer(cmd.seq, arrived)
        return _Command(cmd, arrived, self.world.t)

    def _newest(self, latest: _Command | None, book: _Book) -> _Command | None:
        """Real time: every queued command is taken, the newest valid one wins."""
        while True:
            try:
                item = self._inbox.get_nowait()
            except queue.Empty:
                return latest
            latest = self._take(*item, book) or latest

    def _await_answer(self, seq: int, latest: _Command | None, book: _Book, until: float) -> _Command | None:
        """Real time, past the tick's start: take commands until the one answering state ``seq`` is in
        (or ``until``); the newest valid one wins, as in :meth:`_newest`."""
        while not book.answered(seq):
            remaining = until - time.perf_counter()
            if remaining <= 0:
                break
            try:
                item = self._inbox.get(timeout=remaining)
            except queue.Empty:
                break
            if item is None:
                break
            latest = self._take(*item, book) or latest
        return latest

    def _answer_to(self, seq: int, latest: _Command | None, book: _Book,
                   timeout: float) -> tuple[_Command | None, bool]:
        """Lockstep: wait up to ``timeout`` for the command answering state ``seq``; apply exactly it.
        Late duplicates answering older states are ignored; other publishers' commands count."""
        t_end = time.perf_counter() + timeout
        while True:
            remaining = t_end - time.perf_counter()
            try:
                item = self._inbox.get(timeout=remaining) if remaining > 0 else self._inbox.get_nowait()
            except queue.Empty:
                return latest, False
            c = self._take(*item, book)
            if c is None:
                continue
            if book.answers(c.cmd):
                if c.cmd.seq == seq:
                    return c, True
                continue            # an older state's answer (e.g. to a re-published state)
            latest = c              # teleoperation or another tool: not ours to match

    # ------------------------------------------------------------------ loop
    def run(self, stop: threading.Event | None = None, faces: Sequence["Face"] = ()) -> dict:
        """Tick until the duration or ``stop``; each face's ``on_tick(state, push_force)`` gets every state
        as it is published, with the push of the step that led to it (in this thread).

        One tick: **publish** the state the last step left (encode, put, every ``SAMPLED_STATE_EVERY``-th
        on ``state_sampled`` too, hand it to the faces), wait (for the answer in lockstep; for the period's
        end, then briefly for the answer, in real time),
        **control** (take the queued commands, the robot's own limits, pushes, torques), **physics** (one
        step, one read of the arm: the next state and the next control's input). The thread CPU of the
        three stages is sampled (:class:`~sim.stagecpu.StageCpu`) and reported as ``tick_cpu_us``."""
        s, k = self.settings, self.keys
        stop = stop or threading.Event()
        state_pub = self.session.declare_publisher(k.state, encoding=json_encoding("lfd.RobotState"),
                                                   express=True, congestion_control=zenoh.CongestionControl.DROP)
        sampled_pub = self.session.declare_publisher(k.state_sampled, encoding=json_encoding("lfd.RobotState"),
                                                     express=True, congestion_control=zenoh.CongestionControl.DROP)
        wrench_pub = self.session.declare_publisher(k.wrench_external,
                                                    encoding=json_encoding(WrenchStamped.SCHEMA_NAME))
        sub = self.session.declare_subscriber(k.cmd_ee_velocity, self._inbox)
        push_sub = self.session.declare_subscriber(k.cmd_push, self._push_inbox)
        token = self.session.liveliness().declare_token(k.alive)
        book = _Book()
        rows = (None if s.tick_log is None else
                _RowQueue(TickLogWriter(s.tick_log, {"settings": {k_: str(v_) for k_, v_ in vars(s).items()}}), book))
        cpu = StageCpu(TICK_STAGES)
        latest: _Command | None = None
        holding = False
        pushing = False
        push_label = ""
        force = _NO_FORCE
        n_ticks = None if s.duration is None else int(round(s.duration / s.dt))
        panda, world, controller, limiter = self.panda, self.world, self.controller, self.limiter
        scheduled = bool(self.pushes.pushes)
        gil = HotLoopGil().enter()
        try:
            if s.lockstep:
                self._wait_for_subscriber(state_pub, stop, faces)
            cpu0, wall0 = time.process_time(), time.perf_counter()
            pacer = Pacer(s.dt)
            seq = 0
            reading = panda.read()
            state = panda.state_of(reading, seq, world.t)
            while not stop.is_set() and (n_ticks is None or seq < n_ticks):
                # publish the state, then wait: for its answer (lockstep) or for the tick's end (real
                # time: the answer arrives while this thread sleeps, so the callback gets the GIL at once)
                cpu.sample()
                payload = state.encode()
                sent_wall = book.sent(seq, state.t)
                state_pub.put(payload)
                if seq % SAMPLED_STATE_EVERY == 0:
                    sampled_pub.put(payload)
                for face in faces:
                    face.on_tick(state, force)
                cpu.mark(PUBLISH)
                if s.lockstep:
                    latest, ok = self._wait_answer(state_pub, payload, seq, latest, book)
                    if not ok:
                        self.stats["timeouts"] += 1
                    cpu.mark(None)
                else:
                    pacer.wait()
                    cpu.mark(None)
                    latest = self._newest(latest, book)
                    if not book.answered(seq) and s.answer_grace > 0:
                        cpu.mark(CONTROL)
                        latest = self._await_answer(seq, latest, book, pacer.next + s.answer_grace)
                        cpu.mark(None)          # waiting (and the wake-up's cost) is no stage's work
                    if not book.answered(seq):
                        self.stats["late"] += 1   # this tick goes on without the answer to its state
                # too old (or none yet)? hold still where the arm is
                if latest is None:
                    age = math.inf
                elif s.lockstep:
                    age = world.t - latest.arrived_sim
                else:
                    age = time.perf_counter() - latest.arrived_wall
                hold = age > s.deadline
                if hold != holding:
                    self._hold_changed(hold, latest, reading)
                if hold and self.teach_when_idle and not self.teaching:
                    self._teacher.reset()            # yield from here, keeping orientation and posture
                holding = hold
                self.teaching = hold and self.teach_when_idle
                if hold:
                    v, w = _ZERO3, _ZERO3
                else:                                # the robot's own bounds, whoever sent the command
                    v = limiter.bound(latest.cmd.linear, world.t)
                    w = limiter.angular_bound(latest.cmd.angular)
                if len(self._push_inbox):
                    self._take_pushes()
                if scheduled or self.live_pushes:
                    force = self.pushes.force_at(world.t)
                    if self.live_pushes:
                        force = force + self.live_pushes.force_at(world.t)
                    active = bool(force.any())
                else:
                    force, active = _NO_FORCE, False
                if active:
                    push_label = ",".join(p.label for p in self.pushes.active(world.t)
                                          + self.live_pushes.active(world.t))
                if active or pushing:       # publish during a push and once after it (zero, same label)
                    wrench_pub.put(WrenchStamped(t=world.t, force=list(force), source="push",
                                                 label=push_label).encode())
                pushing = active
                panda.apply_torque_list(self._teacher.torques(reading) if self.teaching else
                                        controller.torque_list(v, s.dt, w, reading))
                if active:
                    panda.apply_external_force(force, reading.xyz)
                cpu.mark(CONTROL)
                t_pub, position = state.t, reading.xyz
                world.step()
                seq += 1
                reading = panda.read()
                state = panda.state_of(reading, seq, world.t)
                cpu.mark(PHYSICS)
                if rows is not None:
                    rows.add(seq - 1, (t_pub, sent_wall, hold, -1 if latest is None else latest.cmd.seq,
                                       age, position, v, force))
                cpu.mark(LOG)
                cpu.done()
                self.stats["ticks"] = seq
            if not s.lockstep:
                self.stats["overruns"] = pacer.overruns
                time.sleep(0.05)             # the answer to the last state
                latest = self._newest(latest, book)
            self.stats["cpu_s"] = time.process_time() - cpu0      # whole process, zenoh threads included
            self.stats["wall_s"] = time.perf_counter() - wall0
        finally:
            gil.exit()
            for d in (token, push_sub, sub, wrench_pub, sampled_pub, state_pub):
                try:
                    d.undeclare()
                except Exception:
                    pass
            if rows is not None:
                rows.drain()                 # the last ANSWER_HORIZON rows, their answers still in the book
            book.finalise_all()
            self.stats["lost"] = book.lost
            self.stats["latency_ms"] = book.latency_ms()
            self.stats["tick_cpu_us"] = cpu.summary()
            self.stats["dropped"] = self.drops.counts()
            self.stats["malformed"] = self.stats["dropped"].get("malformed", 0)
            self.stats["final_position"] = self.panda.read().ee_position.tolist()
            if rows is not None:
                rows.close(self.stats)
        return self.stats

    def _hold_changed(self, hold: bool, latest: _Command | None, reading: PandaReading) -> None:
        """Into a hold: desired pose := measured pose, the limiter forgets (stopping is immediate). Out of
        it: from where the arm is now, not from where it began to hold (no catch-up jump), the command
        ramping from the arm's own velocity (a held arm still settles: ramping from a zero it is not at
        made the arm overshoot the plateau); after teaching, from rest, in the posture it was left in
        (not carrying on with the hand's motion)."""
        s = self.settings
        if hold:
            self.controller.reset()
            self.limiter.reset()
            self.stats["holds"] += 1
            if latest is not None:
                level = _hold_notice_level(latest.cmd, self.teach_when_idle)
                # a stream stalling mid-press (a loaded machine) is news once per press, not at every stall:
                # told again only after the stream came to a stop (a release holds at debug level)
                if level == logging.INFO:
                    if self._stall_told:
                        level = logging.DEBUG
                    self._stall_told = True
                elif level == logging.DEBUG:
                    self._stall_told = False
                log.log(level, "command older than %.0f ms: %s", 1e3 * s.deadline,
                        "teaching mode" if self.teach_when_idle else "holding still")
        elif self.teaching:
            self.controller.reset(posture=True)
        else:
            v0 = self.limiter.start_from(reading.vel, self.world.t)
            self.controller.reset(posture=False, velocity=v0)

    def _take_pushes(self) -> None:
        """Start the pushes requested on ``<robot>/cmd/push`` (decoded and bounded here, in the tick)."""
        key = self.keys.cmd_push
        while True:
            try:
                _, sample = self._push_inbox.get_nowait()
            except queue.Empty:
                return
            try:
                req = PushRequest.decode(sample.payload.to_bytes(), key, 4096)
            except MessageError as e:
                self.drops.drop("malformed", str(e))
                continue
            if self.live_pushes.add(req.force, req.duration, req.label or "push", self.world.t):
                log.info("push %r from %s: %.0f N for %.2f s", req.label, req.source or "?",
                         float(np.linalg.norm(req.force)), req.duration)
            else:
                self.drops.drop("busy", f"{key}: {self.live_pushes.max_active} pushes already act")

    def _wait_for_subscriber(self, pub: zenoh.Publisher, stop: threading.Event, faces: Sequence["Face"]) -> None:
        """Lockstep: wait until someone will answer states — on the JSON key or through a face."""
        def listened() -> bool:
            return bool(pub.matching_status.matching) or any(
                getattr(f, "listening", lambda: False)() for f in faces)

        t_end = time.monotonic() + self.settings.wait_for_subscriber
        while not listened() and time.monotonic() < t_end and not stop.is_set():
            time.sleep(0.01)
        if not listened():
            log.warning("lockstep: nobody subscribes to %s after %.0f s; ticking anyway",
                        self.keys.state, self.settings.wait_for_subscriber)

    def _wait_answer(self, pub: zenoh.Publisher, payload: bytes, seq: int, latest: _Command | None,
                     book: _Book) -> tuple[_Command | None, bool]:
        s = self.settings
        t_end = time.perf_counter() + s.lockstep_timeout
        while True:
            wait = min(s.lockstep_republish, t_end - time.perf_counter())
            latest, ok = self._answer_to(seq, latest, book, wait)
            if ok or time.perf_counter() >= t_end:
                return latest, ok
            pub.put(payload)                 # the state (or its answer) may have been dropped


def _hold_notice_level(last: VelocityCommand, teaching: bool) -> int:
    """How loudly to say that the arm holds because commands stopped: a warning when a policy stops, news
    when a teleoperator's stream stops mid-motion, and nothing worth a line (debug) when its last command
    was a stop — a key released, a stop button — so a person's terminal gets no line per release."""
    if not (teaching or last.source in TELEOP_SOURCES):
        return logging.WARNING
    return logging.DEBUG if not any(last.linear) and not any(last.angular) else logging.INFO


def run_node(settings: NodeSettings, session_factory: Any, stop: threading.Event,
             faces: Sequence[FaceFactory] = ()) -> dict:
    """Open a session, run the robot until done or ``stop``; ``faces`` are attached to it meanwhile (a
    face with ``stats()`` reports under its ``name``). A face that keeps dying stops the robot:
    :class:`~sim.faces.FaceDied`."""
    with session_factory() as session:
        node = RobotNode(session, settings)
        opened: list[Face] = []
        try:
            for make in faces:
                opened.append(make(session, node, stop))
            log.info("robot %s up (%s): Ctrl-C or SIGTERM stops it", settings.robot,
                     "lockstep" if settings.lockstep else f"{1 / settings.dt:g} Hz real time")
            stats = node.run(stop, faces=opened)
        finally:
            for f in reversed(opened):
                f.close()
            node.world.close()
        for f in opened:
            if hasattr(f, "stats"):
                stats[getattr(f, "name", type(f).__name__)] = f.stats()
            if getattr(f, "fatal", None):
                raise FaceDied(f.fatal)
        return stats
