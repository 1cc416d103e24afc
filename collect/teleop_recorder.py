"""The teleoperation recorder: what a person does with the arm, as episodes in an MCAP recording.

One recorder serves every way of driving the arm — the keyboard (``collect teleop``), Foxglove's
Teleop panel, the mouse in PyBullet's window, any tool on zenoh — because it listens where they all
meet:

    <robot>/episode/control   lfd.EpisodeControl  start / stop / discard requests (keyboard, Foxglove)
                                                  -> written, and announced as lfd.EpisodeEvent on
                                                     <robot>/episode (for other recorders; not back to us)
    <robot>/episode           lfd.EpisodeEvent    events from another tool, followed as they are
    <robot>/cmd/ee_velocity   lfd.VelocityCommand recorded, and counted per ``source`` for each episode
    <robot>/camera/*/*        camera images and calibrations (``sim run --camera``), recorded inside
                              episodes (:mod:`collect.cameras`)

States come either from the robot in this process (:meth:`TeleopRecorder.on_tick`, the node's tick
thread: one deque append every ``every`` ticks) or from zenoh (:meth:`follow`); this recorder's own
thread decodes, writes and keeps the books, so the tick thread never waits on the disk. Samples are
written only inside episodes, ``/tf`` at ``TF_RATE``. A sample taken while the robot is in teaching
mode and moving counts as source ``mouse`` (the arm is being dragged). Each episode's sources go
into its ``lfd.episode`` metadata (``collect info`` lists them).
"""

from __future__ import annotations

import logging
import queue
import threading
from collections import Counter, deque
from dataclasses import dataclass
from typing import Callable

import numpy as np
import zenoh

from collect.cameras import CameraWriter
from collect.live import _Sink
from collect.mcap_io import RecordingWriter
from sim.bus.boundary import DropLog, Inbox
from sim.bus.messages import (MAX_IMAGE_BYTES, TF_TOPIC, EpisodeControl, EpisodeEvent, Keys, MessageError, RobotState,
                              VelocityCommand, WrenchStamped, frame_transform, frame_transforms)
from sim.supervisor import supervise

log = logging.getLogger("collect.teleop")
TF_RATE = 25.0               # Hz of /tf in the recording (Foxglove interpolates)
DRAGGED_SPEED = 0.005        # m/s: a sample in teaching mode faster than this was moved by the hand
STATE_BACKLOG = 4096         # samples waiting to be written (40 s at 100 Hz)


@dataclass
class Status:
    """What the status line shows (a snapshot; read from any thread)."""

    episode: int | None = None       # open episode index
    recorded_s: float = 0.0          # of the open episode
    complete: int = 0
    discarded: int = 0
    aborted: int = 0
    t: float = 0.0
    position: tuple[float, float, float] | None = None
    speed: float = 0.0
    messages: int = 0
    dropped: int = 0


class TeleopRecorder:
    """Records a teleoperated robot into ``writer`` (see the module doc); ``close`` ends it."""

    def __init__(self, writer: RecordingWriter, session: zenoh.Session, keys: Keys, every: int,
                 teaching: Callable[[], bool] | None = None, demos: int | None = None,
                 on_done: Callable[[], None] | None = None):
        self.w, self.session, self.keys, self.every = writer, session, keys, every
        self.teaching = teaching or (lambda: False)
        self.demos, self.on_done = demos, on_done
        self.drops = DropLog(log, reasons=("malformed",))
        self.sink = _Sink(writer, keys, auto_episode=False, drops=self.drops)
        self.sink.on_episode_end = self._episode_ended
        self._states: deque = deque(maxlen=STATE_BACKLOG)     # (state, push, teaching): the hand-over
        self._inbox = Inbox(self.drops, capacity=4096)         # commands, controls, events
        self._notes: deque = deque(maxlen=256)                 # log lines from other threads
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._sources: Counter = Counter()
        self._tf_every = max(1, int(round(1000.0 / every / TF_RATE)))
        self._twin = None
        self._status = Status()
        self._followers: list = []
        self._episode_t0 = 0.0
        self._last_push = np.zeros(3)
        self._announce = session.declare_publisher(keys.episode, allowed_destination=zenoh.Locality.REMOTE)
        self._subs = [session.declare_subscriber(k, self._inbox)
                      for k in (keys.episode_control, keys.episode, keys.cmd_ee_velocity)]
        # images are the big payloads: a queue of their own, capped for them (a few seconds of frames)
        self.cameras = CameraWriter(writer, keys, self.drops)
        self._images = Inbox(self.drops, max_bytes=MAX_IMAGE_BYTES, capacity=256, budget=64 * 1024 * 1024)
        self._subs.append(session.declare_subscriber(keys.cameras, self._images))
        self.thread = supervise(self._loop, "teleop-recorder", self._stop, self._fatal)
        self.fatal: str | None = None

    # ------------------------------------------------------------ feeding
    def on_tick(self, state: RobotState, push: np.ndarray) -> None:
        """The robot's tick thread: every ``every``-th state (and every push) is handed over, O(1)."""
        if state.seq % self.every == 0:
            self._states.append((state, push, self.teaching()))
            self._wake.set()

    def follow(self) -> None:
        """Take states and pushes from zenoh instead (a robot in another process)."""
        def state(sample) -> None:
            self._states.append((sample, None, False))
            self._wake.set()
        self._followers = [self.session.declare_subscriber(self.keys.state, state),
                           self.session.declare_subscriber(self.keys.wrench_external, self._inbox)]

    def note(self, text: str) -> None:
        """A line for the recording's ``/log`` (e.g. the keys a person pressed), from any thread."""
        self._notes.append(text)
        self._wake.set()

    @property
    def recording(self) -> bool:
        return self.w.open_episode is not None

    def status(self) -> Status:
        s = self._status
        s.messages, s.dropped = self.w.message_count, self.drops.total
        return s

    # ------------------------------------------------------------ the recorder's thread
    def _loop(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(0.05)
            self._wake.clear()
            self._drain()

    def _drain(self) -> None:
        while True:          # commands, controls and events first: they stamp with the latest state's time
            try:
                item = self._inbox.get_nowait()
            except queue.Empty:
                break
            if item is not None:
                self._handle(item[1])
        while True:
            try:
                item = self._images.get_nowait()
            except queue.Empty:
                break
            if item is not None and self.w.open_episode is not None:
                self.cameras.sample(str(item[1].key_expr), item[1].payload.to_bytes())
        while self._states:
            state, push, teaching = self._states.popleft()
            if push is None:              # a zenoh sample (follow mode)
                try:
                    state = RobotState.decode(state.payload.to_bytes(), self.keys.state)
                except MessageError as e:
                    self.drops.drop("malformed", str(e))
                    continue
                if state.seq % self.every:
                    continue
                push = self._last_push
            self._sample(state, np.asarray(push, dtype=float), teaching)
        while self._notes:
            self.w.log(self.sink.last_t, "info", self._notes.popleft(), name="collect.teleop")

    def _sample(self, state: RobotState, push: np.ndarray, teaching: bool) -> None:
        st = self._status
        st.t, st.position = state.t, tuple(state.ee_position)
        st.speed = float(np.linalg.norm(state.ee_linear_velocity))
        self.sink.last_t = max(self.sink.last_t, state.t)
        if self.w.open_episode is None:
            return
        self.sink.state(state)
        if teaching and st.speed > DRAGGED_SPEED:
            self._sources["mouse"] += 1
        if np.any(push):
            self.w.write(self.sink.t_wrench, WrenchStamped.SCHEMA_NAME,
                         WrenchStamped(t=state.t, force=push.tolist(), source="push", label="push"), state.t)
        if (state.seq // self.every) % self._tf_every == 0:
            if self._twin is None:        # after the robot's first state: see LiveView._twin_of
                from sim.world.panda import KinematicTwin
                self._twin = KinematicTwin()
            links = self._twin.transforms(self._twin.poses(state.q))
            self.w.write(TF_TOPIC, "foxglove.FrameTransforms",
                         frame_transforms([frame_transform(state.t, *tr) for tr in links]), state.t)
        st.recorded_s = state.t - self._episode_t0

    def _handle(self, sample: zenoh.Sample) -> None:
        k, key = self.keys, str(sample.key_expr)
        payload = sample.payload.to_bytes()
        try:
            if key == k.episode_control:
                self._control(EpisodeControl.decode(payload, key).action)
            elif key == k.episode:
                self._event(EpisodeEvent.decode(payload, key))
            elif key == k.cmd_ee_velocity:
                c = VelocityCommand.decode(payload, key)
                if self.w.open_episode is not None:
                    self.w.write(self.sink.t_cmd, VelocityCommand.SCHEMA_NAME, c, self.sink.last_t)
                    if any(c.linear) or any(c.angular):
                        self._sources[c.source or "unnamed"] += 1
            elif key == k.wrench_external:
                self._last_push = np.asarray(WrenchStamped.decode(payload, key).force, dtype=float)
        except MessageError as e:
            self.drops.drop("malformed", str(e))

    def _control(self, action: str) -> None:
        t = self.sink.last_t
        if action == "start" and self.w.open_episode is None:
            ev = EpisodeEvent(t=t, episode=self.sink.next_index, event="start", task=self.w.run.task)
        elif action == "stop" and self.w.open_episode is not None:
            ev = EpisodeEvent(t=t, episode=self.w.open_episode, event="end", task=self.w.run.task)
        elif action == "discard":
            ev = EpisodeEvent(t=t, episode=-1, event="discard", task=self.w.run.task)
        else:
            log.info("episode %s: nothing to do (%s)", action,
                     "one is being recorded" if self.w.open_episode is not None else "none is being recorded")
            return
        done = self._event(ev)
        if done is not None:
            self._announce.put(done.encode())

    def _event(self, ev: EpisodeEvent) -> EpisodeEvent | None:
        """Apply an episode event; returns what was written (None: nothing)."""
        if ev.event == "start":
            self._sources.clear()
            self._episode_t0 = self.sink.last_t
        written = self.sink.episode(ev, self.sink.last_t)
        st = self._status
        st.episode = self.w.open_episode
        st.complete, st.discarded, st.aborted = self.sink.complete, self.sink.discarded, self.sink.aborted
        if ev.event == "start":
            st.recorded_s = 0.0
        if self.demos is not None and self.sink.complete >= self.demos and self.on_done is not None:
            self.on_done()
        return written

    def _episode_ended(self) -> dict:
        """Metadata settings of the episode being closed: who moved the arm."""
        return {"sources": dict(self._sources)}

    def _fatal(self, reason: str) -> None:
        self.fatal = reason
        log.error("the recorder stopped: %s", reason)
        self._stop.set()

    # ------------------------------------------------------------ lifetime
    def close(self) -> None:
        """Record what is still queued, close the open episode as aborted, stop."""
        for s in self._subs + self._followers:
            try:
                s.undeclare()
            except Exception:
                pass
        self._stop.set()
        self.thread.join(10)
        self._drain()
        if self.w.open_episode is not None:
            self.w.end_episode(self.sink.last_t, aborted=True, note="recording stopped inside the episode")
            self.sink.aborted += 1
        try:
            self._announce.undeclare()
        except Exception:
            pass
        if self._twin is not None:
            self._twin.close()
