"""``sim run``: the simulated Panda as a zenoh node.

Each control tick (1 kHz) the node

1. takes the newest end-effector velocity command from ``<robot>/cmd/ee_velocity`` — from any
   publisher: the policy, a teleoperation tool — unless it is older than ``deadline``, in which case
   the arm holds still where it is (desired pose := measured pose, zero velocity);
2. applies the scripted push of this instant (``--pushes``) and publishes it on
   ``<robot>/wrench/external``;
3. computes the Cartesian impedance torques, steps physics, and publishes ``<robot>/state``
   (time, ``seq``, joints, end-effector pose and twist).

Two clocks:

- **real time** (default): ticks are paced to the wall clock; a command answering state ``n``
  normally arrives during the sleep before tick ``n+1``. Late or lost commands are tolerated: the
  previous command stays in force until its deadline. Command age is measured on the wall clock.
- **lockstep** (``--lockstep``): after publishing state ``n`` the tick waits (up to ``lockstep_timeout``,
  re-publishing the state now and then in case it was dropped) for the command carrying ``seq n``.
  Physics then only depends on the commands, never on scheduling: deterministic, for tests and
  benchmarks. Command age is measured in simulation time.

zenoh callbacks only enqueue ``(arrival time, payload)``: decoding and control happen in the tick
loop (DESIGN §5). A liveliness token ``<robot>/alive`` says the robot is up. ``tick_log`` (npz) keeps
one row per tick — what the benchmark and the tests read.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import zenoh

from sim.messages import Keys, MessageError, RobotState, VelocityCommand, WrenchStamped
from sim.transport import json_encoding

log = logging.getLogger("sim.node")


@dataclass(frozen=True)
class NodeSettings:
    robot: str = "panda"
    lockstep: bool = False
    duration: float | None = None          # s of simulation time; None: until stopped
    dt: float = 1e-3                       # control and physics period (s)
    deadline: float = 0.05                 # s after which a command no longer counts: hold still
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


@dataclass
class TickLog:
    """Per-tick record; ``latency`` is state publish -> arrival of the command answering it (s, NaN: none)."""

    t: list[float] = field(default_factory=list)
    wall: list[float] = field(default_factory=list)
    hold: list[bool] = field(default_factory=list)
    cmd_seq: list[int] = field(default_factory=list)       # seq of the command applied (-1: none)
    cmd_age: list[float] = field(default_factory=list)     # its age when applied (s; clock of the mode)
    position: list[list[float]] = field(default_factory=list)
    velocity_cmd: list[list[float]] = field(default_factory=list)
    push: list[list[float]] = field(default_factory=list)

    def save(self, path: Path, latency: np.ndarray, meta: dict) -> None:
        np.savez(path, t=np.array(self.t), wall=np.array(self.wall), hold=np.array(self.hold, dtype=bool),
                 cmd_seq=np.array(self.cmd_seq, dtype=np.int64), cmd_age=np.array(self.cmd_age),
                 position=np.array(self.position).reshape(-1, 3),
                 velocity_cmd=np.array(self.velocity_cmd).reshape(-1, 3),
                 push=np.array(self.push).reshape(-1, 3), latency=latency,
                 meta=np.array(json.dumps(meta)))


class Pacer:
    """Sleeps to a fixed period on the wall clock; resynchronises after a long stall (no burst)."""

    def __init__(self, period: float, max_behind: float = 0.05):
        self.period, self.max_behind = period, max_behind
        self.next = time.perf_counter()
        self.overruns = 0

    def wait(self) -> None:
        self.next += self.period
        delay = self.next - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        elif -delay > self.max_behind:
            self.overruns += 1
            self.next = time.perf_counter()


@dataclass
class _Command:
    cmd: VelocityCommand
    arrived_wall: float
    arrived_sim: float


@dataclass
class _Book:
    """What was sent when, to match commands to the states they answer."""

    sent_wall: dict[int, float] = field(default_factory=dict)
    sent_t: dict[int, float] = field(default_factory=dict)
    latency_s: np.ndarray = field(default_factory=lambda: np.full(1 << 16, np.nan))   # by seq; grows

    def answers(self, cmd: VelocityCommand) -> bool:
        t = self.sent_t.get(cmd.seq)
        return t is not None and abs(t - cmd.t) < 1e-9

    def answered(self, seq: int) -> bool:
        return seq < len(self.latency_s) and not np.isnan(self.latency_s[seq])

    def note_answer(self, seq: int, arrived: float) -> None:
        if self.answered(seq):
            return                           # a duplicate (answer to a re-published state)
        if seq >= len(self.latency_s):
            self.latency_s = np.concatenate([self.latency_s, np.full(len(self.latency_s), np.nan)])
        self.latency_s[seq] = arrived - self.sent_wall[seq]

    def sent(self, seq: int, t: float) -> None:
        self.sent_wall[seq], self.sent_t[seq] = time.perf_counter(), t
        old = seq - 5000                     # keep the tables small on endless runs
        self.sent_wall.pop(old, None)
        self.sent_t.pop(old, None)


class RobotNode:
    """The robot on an open zenoh session. ``run(stop)`` ticks until the duration or ``stop``."""

    def __init__(self, session: zenoh.Session, settings: NodeSettings):
        from sim.control import CartesianImpedanceController
        from sim.pushes import schedule
        from sim.world import World

        self.session, self.settings = session, settings
        self.keys = Keys(settings.robot)
        self.world = World(gui=settings.gui, dt=settings.dt, seed=settings.seed, realtime=False)
        self.panda = self.world.panda
        start, plane_axes = self._start()
        if start is not None:
            self.panda.reset_to_ee(start)
        self.controller = (CartesianImpedanceController(self.panda) if settings.stiffness is None else
                           CartesianImpedanceController(self.panda, stiffness=settings.stiffness))
        horizon = settings.duration if settings.duration is not None else 24 * 3600.0
        self.pushes = schedule(settings.pushes, horizon, seed=settings.seed, plane_axes=plane_axes)
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.stats = {"ticks": 0, "commands": 0, "malformed": 0, "late": 0, "lost": 0,
                      "timeouts": 0, "holds": 0, "overruns": 0, "sources": {}}

    def _start(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        """Start position (None: the ready posture) and the task plane the pushes lie in."""
        s = self.settings
        position, plane = None, None
        if s.task is not None:
            from sim.tasks import get_task

            task = get_task(s.task)
            position = np.asarray(task.start_poses(1, self.world.rng)[0], dtype=float)
            plane = task.plane_axes
        if s.start_position is not None:
            position = np.asarray(s.start_position, dtype=float)
        return position, plane

    # ------------------------------------------------------------------ inbox
    def _on_command(self, sample: zenoh.Sample) -> None:
        self._inbox.put((time.perf_counter(), sample.payload.to_bytes()))   # nothing else in a callback

    def _take(self, arrived: float, payload: bytes, book: "_Book") -> _Command | None:
        """Decode one queued command and note its latency if it answers a state we sent."""
        try:
            cmd = VelocityCommand.decode(payload, self.keys.cmd_ee_velocity)
        except MessageError as e:
            self.stats["malformed"] += 1
            m = self.stats["malformed"]
            if m in (1, 10, 100, 1000) or m % 10000 == 0:
                log.warning("dropped command #%d: %s", m, e)
            return None
        self.stats["commands"] += 1
        sources = self.stats["sources"]
        sources[cmd.source] = sources.get(cmd.source, 0) + 1
        if book.answers(cmd):
            book.note_answer(cmd.seq, arrived)
        return _Command(cmd, arrived, self.world.t)

    def _newest(self, latest: _Command | None, book: "_Book") -> _Command | None:
        """Real time: every queued command is taken, the newest valid one wins."""
        while True:
            try:
                arrived, payload = self._inbox.get_nowait()
            except queue.Empty:
                return latest
            latest = self._take(arrived, payload, book) or latest

    def _answer_to(self, seq: int, latest: _Command | None, book: "_Book",
                   timeout: float) -> tuple[_Command | None, bool]:
        """Lockstep: wait up to ``timeout`` for the command answering state ``seq``; apply exactly it.
        Late duplicates answering older states are ignored; other publishers' commands count."""
        t_end = time.perf_counter() + timeout
        while True:
            remaining = t_end - time.perf_counter()
            try:
                arrived, payload = self._inbox.get(timeout=max(remaining, 0.0)) if remaining > 0 \
                    else self._inbox.get_nowait()
            except queue.Empty:
                return latest, False
            c = self._take(arrived, payload, book)
            if c is None:
                continue
            if book.answers(c.cmd):
                if c.cmd.seq == seq:
                    return c, True
                continue            # an older state's answer (e.g. to a re-published state)
            latest = c              # teleoperation or another tool: not ours to match

    # ------------------------------------------------------------------ loop
    def run(self, stop: threading.Event | None = None,
            on_tick: Callable[[RobotState, np.ndarray], None] | None = None) -> dict:
        """Tick until the duration or ``stop``; ``on_tick(state, push_force)`` after every physics step
        (in this thread: a recorder writes there)."""
        s, k = self.settings, self.keys
        stop = stop or threading.Event()
        state_pub = self.session.declare_publisher(k.state, encoding=json_encoding("lfd.RobotState"),
                                                   express=True, congestion_control=zenoh.CongestionControl.DROP)
        wrench_pub = self.session.declare_publisher(k.wrench_external,
                                                    encoding=json_encoding(WrenchStamped.SCHEMA_NAME))
        sub = self.session.declare_subscriber(k.cmd_ee_velocity, self._on_command)
        token = self.session.liveliness().declare_token(k.alive)
        log_ = TickLog() if s.tick_log is not None else None
        book = _Book()
        latest: _Command | None = None
        holding = False
        pushing = False
        push_label = ""
        n_ticks = None if s.duration is None else int(round(s.duration / s.dt))
        try:
            if s.lockstep:
                self._wait_for_subscriber(state_pub, stop)
            cpu0, wall0 = time.process_time(), time.perf_counter()
            pacer = Pacer(s.dt)
            seq = 0
            state = self.panda.state(seq)
            while not stop.is_set() and (n_ticks is None or seq < n_ticks):
                # publish the state, then wait: for its answer (lockstep) or for the tick's end (real
                # time: the answer arrives while this thread sleeps, so the callback gets the GIL at once)
                payload = state.encode()
                book.sent(seq, state.t)
                state_pub.put(payload)
                if s.lockstep:
                    latest, ok = self._wait_answer(state_pub, payload, seq, latest, book)
                    if not ok:
                        self.stats["timeouts"] += 1
                else:
                    pacer.wait()
                    latest = self._newest(latest, book)
                    if not book.answered(seq):
                        self.stats["late"] += 1   # this tick goes on without the answer to its state
                # too old (or none yet)? hold still where the arm is
                if latest is None:
                    age = np.inf
                elif s.lockstep:
                    age = self.world.t - latest.arrived_sim
                else:
                    age = time.perf_counter() - latest.arrived_wall
                hold = age > s.deadline
                if hold and not holding:
                    self.controller.reset()          # desired pose := measured pose
                    self.stats["holds"] += 1
                    if latest is not None:
                        log.warning("command older than %.0f ms: holding still", 1e3 * s.deadline)
                holding = hold
                v = np.zeros(3) if hold else np.asarray(latest.cmd.linear)
                w = np.zeros(3) if hold else np.asarray(latest.cmd.angular)
                reading = self.panda.read()
                force = np.asarray(self.pushes.force_at(self.world.t), dtype=float)
                active = bool(np.any(force != 0.0))
                if active:
                    push_label = ",".join(p.label for p in self.pushes.active(self.world.t))
                if active or pushing:       # publish during a push and once after it (zero, same label)
                    wrench_pub.put(WrenchStamped(t=self.world.t, force=force.tolist(), source="push",
                                                 label=push_label).encode())
                pushing = active
                tau = self.controller.torques(v, s.dt, w, reading)
                self.panda.apply_torques(tau)
                if active:
                    self.panda.apply_external_force(force)
                if log_ is not None:
                    log_.t.append(state.t)
                    log_.wall.append(book.sent_wall[seq])
                    log_.hold.append(hold)
                    log_.cmd_seq.append(-1 if latest is None else latest.cmd.seq)
                    log_.cmd_age.append(float(age))
                    log_.position.append(list(reading.ee_position))
                    log_.velocity_cmd.append(v.tolist())
                    log_.push.append(force.tolist())
                self.world.step()
                seq += 1
                self.stats["ticks"] = seq
                state = self.panda.state(seq)
                if on_tick is not None:
                    on_tick(state, force)
            if not s.lockstep:
                self.stats["overruns"] = pacer.overruns
                time.sleep(0.05)             # the answer to the last state
                latest = self._newest(latest, book)
            self.stats["cpu_s"] = time.process_time() - cpu0      # whole process, zenoh threads included
            self.stats["wall_s"] = time.perf_counter() - wall0
        finally:
            for d in (token, sub, wrench_pub, state_pub):
                try:
                    d.undeclare()
                except Exception:
                    pass
        n = self.stats["ticks"]
        lat = np.full(n, np.nan)
        m = min(n, len(book.latency_s))
        lat[:m] = book.latency_s[:m]
        self.stats["lost"] = int(np.isnan(lat).sum())
        self.stats["latency_ms"] = _percentiles(lat * 1e3)
        self.stats["final_position"] = self.panda.read().ee_position.tolist()
        if log_ is not None:
            log_.save(s.tick_log, lat, {"settings": {k_: str(v_) for k_, v_ in vars(s).items()},
                                        "stats": self.stats})
        return self.stats

    def _wait_for_subscriber(self, pub: zenoh.Publisher, stop: threading.Event) -> None:
        t_end = time.monotonic() + self.settings.wait_for_subscriber
        while not pub.matching_status.matching and time.monotonic() < t_end and not stop.is_set():
            time.sleep(0.01)
        if not pub.matching_status.matching:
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


def _percentiles(ms: np.ndarray) -> dict:
    ok = ms[np.isfinite(ms)]
    if ok.size == 0:
        return {"p50": None, "p99": None, "max": None, "n": 0}
    return {"p50": float(np.percentile(ok, 50)), "p99": float(np.percentile(ok, 99)),
            "max": float(ok.max()), "n": int(ok.size)}


def run_node(settings: NodeSettings, session_factory: Any, stop: threading.Event) -> dict:
    with session_factory() as session:
        node = RobotNode(session, settings)
        try:
            return node.run(stop)
        finally:
            node.world.close()
