"""Recording from zenoh: live traffic (``collect record --from-zenoh``) and teleoperation (``--task teleop``).

Both write the same MCAP layout as kinesthetic recordings (:class:`collect.mcap_io.RecordingWriter`,
schemas from :mod:`sim.bus.messages`), so a served run opens in Foxglove and ``learn fit`` can learn from it:

    <robot>/state            -> /<robot>/state (lfd.RobotState) + derived /<robot>/joint_states,
                                /<robot>/ee_pose, /<robot>/ee_twist (Foxglove's panels)
    <robot>/cmd/ee_velocity  -> /<robot>/cmd/ee_velocity (lfd.VelocityCommand)
    <robot>/wrench/external  -> /<robot>/wrench/external (lfd.WrenchStamped)
    <robot>/episode          -> /episodes (lfd.EpisodeEvent) and the episode metadata records
    <robot>/camera/*/*       -> camera images, calibrations and frames (:mod:`collect.cameras`)

Messages are stamped with their own time (the robot's simulation time). zenoh callbacks only queue
samples; the file is written from the calling thread. Anything else on the key expression (other
keys, malformed or foreign payloads) is counted and skipped, never written.

Episodes are explicit. ``record_from_zenoh`` opens one episode at the first state and closes it when
the recording stops, unless ``<robot>/episode`` events arrive, which then delimit them.
``collect.teleop.record_teleop`` runs the robot itself and records only between ``start`` and
``end``/``abort`` events that an outside tool publishes on ``<robot>/episode``.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import zenoh

from collect.mcap_io import RecordingError, RecordingWriter, RunMetadata
from sim.bus.boundary import DropLog, Inbox
from sim.bus.messages import (DEFAULT_ROBOT, MAX_IMAGE_BYTES, EpisodeEvent, Keys, MessageError, RobotState,
                              TwistInFrame, VelocityCommand, WrenchStamped, ee_pose_from_state,
                              joint_states_from_state, topic)
from sim.bus.transport import ZenohOptions, open_session, query_json

log = logging.getLogger("collect.live")
IDENTITY_AXES = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
NOMINAL_RATE = 1000.0        # Hz: `sim run` publishes a state every control tick
BACKLOG = 65536              # samples waiting to be written (a minute of states at 1 kHz) ...
BACKLOG_BYTES = 64 * 1024 * 1024     # ... and their bytes; past either the oldest are dropped, counted


@dataclass
class LiveSummary:
    path: Path
    source: str                     # "zenoh" | "teleop"
    keyexpr: str
    wall_time_s: float
    messages: int
    states: int
    episodes_complete: int
    episodes_aborted: int
    skipped: dict[str, int] = field(default_factory=dict)
    interrupted: bool = False

    def describe(self) -> str:
        skipped = ", ".join(f"{v} {k}" for k, v in self.skipped.items() if v)
        return (f"{self.path}: {self.source} recording of {self.keyexpr}: {self.states} states, {self.messages} "
                f"messages, {self.episodes_complete} complete episode(s)"
                + (f", {self.episodes_aborted} aborted" if self.episodes_aborted else "")
                + f" in {self.wall_time_s:.1f} s" + (f"; skipped {skipped}" if skipped else "")
                + ("\ninterrupted: the file is valid" if self.interrupted else ""))


def robot_of(keyexpr: str) -> str:
    """The robot prefix a key expression is about (``panda/**`` -> ``panda``)."""
    head = keyexpr.strip("/").split("/", 1)[0]
    return head if head and "*" not in head and "$" not in head else DEFAULT_ROBOT


def _run_metadata(info: dict | None, source: str, robot: str, first: RobotState | None,
                  extra: dict) -> RunMetadata:
    """Task, kind and frame from the policy's ``info`` (what the served model was learned in), else
    a 3-D world frame with the first position seen as a nominal target. An answer that does not make
    valid metadata (a foreign or hostile one) is ignored, with a warning: the recording goes on."""
    if info is not None:
        try:
            run = _metadata_from(info, source, robot, first, extra)
            run.check("policy info")
            return run
        except (RecordingError, TypeError, ValueError, KeyError, AttributeError, IndexError) as e:
            log.warning("policy info does not describe a usable task frame (%s): recording in the world frame",
                        str(e)[:200])
    return _metadata_from(None, source, robot, first, extra)


def _metadata_from(info: dict | None, source: str, robot: str, first: RobotState | None,
                   extra: dict) -> RunMetadata:
    model = (info or {}).get("model") or {}
    meta = model.get("metadata") or {}
    frame = meta.get("frame")
    kind = model.get("kind") if model.get("kind") in ("discrete", "periodic") else "discrete"
    if frame:
        origin, axes = frame["origin"], frame["axes"]
        target = list(meta.get("target") or [0.0] * len(axes))
        plane = "task frame of the served model"
    else:
        origin, axes = [0.0, 0.0, 0.0], IDENTITY_AXES
        tw = model.get("target_world")
        target = list(tw) if tw else (list(first.ee_position) if first is not None else [0.0, 0.0, 0.0])
        plane = "world (x, y, z)"
    return RunMetadata(task=str(meta.get("task") or extra.get("task") or f"live:{robot}"), kind=kind,
                       frame_origin=[float(v) for v in origin], frame_axes=[[float(v) for v in r] for r in axes],
                       plane=plane, target=[float(v) for v in target], rate=NOMINAL_RATE, seed=0,
                       source=source, robot=robot,
                       extra={**extra, "policy": info and {k: info.get(k) for k in ("source", "model", "limits")}})


class _Sink:
    """Decodes queued samples of one robot's keys and writes them; owns the episode bookkeeping."""

    def __init__(self, writer: RecordingWriter, keys: Keys, auto_episode: bool, drops: DropLog):
        self.w, self.keys, self.auto_episode, self.drops = writer, keys, auto_episode, drops
        self.t_state, self.t_joints = topic(keys.state), topic(keys.joint_states)
        self.t_pose, self.t_twist = topic(keys.ee_pose), topic(keys.ee_twist)
        self.t_cmd, self.t_wrench = topic(keys.cmd_ee_velocity), topic(keys.wrench_external)
        self.states = 0
        self.complete = self.aborted = self.discarded = 0
        self.last_t = 0.0
        self.next_index = 0
        self.on_episode_end: Callable[[], dict] | None = None    # settings for the episode's metadata
        from collect.cameras import CameraWriter
        self.cameras = CameraWriter(writer, keys, drops)

    def state(self, s: RobotState) -> None:
        if self.auto_episode and self.w.open_episode is None and self.complete + self.aborted == 0:
            self.w.start_episode(self.next_index, s.t, note="live zenoh recording")
            self.next_index += 1
        t = s.t
        self.w.write(self.t_state, RobotState.SCHEMA_NAME, s, t)
        self.w.write(self.t_joints, "foxglove.JointStates", joint_states_from_state(s), t)
        self.w.write(self.t_pose, "foxglove.PoseInFrame", ee_pose_from_state(s), t)
        self.w.write(self.t_twist, TwistInFrame.SCHEMA_NAME,
                     TwistInFrame(t=t, linear=s.ee_linear_velocity, angular=s.ee_angular_velocity), t)
        self.states += 1
        self.last_t = max(self.last_t, t)

    def episode(self, ev: EpisodeEvent, t: float) -> EpisodeEvent | None:
        """Apply ``ev`` at ``t``, the robot's time now (the event's own stamp comes from another clock);
        returns the event as written (None: nothing to do)."""
        self.auto_episode = False           # the tool delimits episodes from now on
        w = self.w
        if ev.event == "start":
            if w.open_episode is not None:
                w.end_episode(t, aborted=True, note="a new start arrived before the end")
                self.aborted += 1
            index = self.next_index
            w.start_episode(index, t, task=ev.task or None, note=ev.note)
            self.next_index += 1
            return EpisodeEvent(t=t, episode=index, event="start", task=ev.task or w.run.task, note=ev.note)
        if ev.event == "discard":
            was_open = w.open_episode is not None
            settings = self.on_episode_end() if was_open and self.on_episode_end is not None else None
            index = w.discard_episode(t, note=ev.note or "discarded", settings=settings)
            if index is None:
                log.warning("%s: discard without an episode to discard, ignored", self.keys.episode)
                return None
            self.discarded += 1
            self.complete -= not was_open
            return EpisodeEvent(t=t, episode=index, event="discard", task=w.run.task, note=ev.note)
        if w.open_episode is None:
            log.warning("%s: '%s' without an open episode, ignored", self.keys.episode, ev.event)
            return None
        index, aborted = w.open_episode, ev.event == "abort"
        settings = self.on_episode_end() if self.on_episode_end is not None else None
        w.end_episode(t, aborted=aborted, note=ev.note, settings=settings)
        self.aborted += aborted
        self.complete += not aborted
        return EpisodeEvent(t=t, episode=index, event=ev.event, task=w.run.task, note=ev.note)

    def handle(self, sample: zenoh.Sample) -> None:
        k, key = self.keys, str(sample.key_expr)
        payload = sample.payload.to_bytes()
        try:
            if key == k.state:
                self.state(RobotState.decode(payload, key))
            elif key == k.cmd_ee_velocity:
                c = VelocityCommand.decode(payload, key)
                self.w.write(self.t_cmd, VelocityCommand.SCHEMA_NAME, c, c.t)
            elif key == k.wrench_external:
                wr = WrenchStamped.decode(payload, key)
                self.w.write(self.t_wrench, WrenchStamped.SCHEMA_NAME, wr, wr.t)
            elif key == k.episode:
                self.episode(EpisodeEvent.decode(payload, key), self.last_t)
            elif self.cameras.sample(key, payload):
                pass
            elif key == k.state_sampled:
                pass                    # a copy of every 20th state on k.state, recorded there
            else:
                self.drops.drop("other keys", f"{key}: not one of {k.robot}'s recorded keys")
        except MessageError as e:
            self.drops.drop("malformed", str(e))

    def close(self) -> None:
        if self.w.open_episode is not None:
            self.w.end_episode(self.last_t, note="recording stopped")
            self.complete += 1


def _query_info(session: Any, keys: Keys, timeout: float = 1.0) -> dict | None:
    """The served model's info, if a policy answers."""
    try:
        return query_json(session, keys.policy_info, timeout)
    except TimeoutError:
        return None
    except (MessageError, zenoh.ZError) as e:   # a foreign answer: record without it
        log.info("no usable policy info (%s)", e)
    return None


def record_from_zenoh(keyexpr: str, out: str | Path, duration: float | None,
                      zenoh_options: ZenohOptions | None = None,
                      stop: threading.Event | None = None) -> LiveSummary:
    """Record what is published on ``keyexpr`` for ``duration`` s (None: until Ctrl-C/SIGTERM, or
    until ``stop`` is set when another thread runs the recorder)."""
    stop = stop or threading.Event()
    out = Path(out)
    if not out.parent.is_dir():
        raise RecordingError(f"{out}: cannot write (no directory {out.parent})")
    keys = Keys(robot_of(keyexpr))
    drops = DropLog(log, reasons=("other keys", "malformed"))
    inbox = Inbox(drops, max_bytes=MAX_IMAGE_BYTES, capacity=BACKLOG, budget=BACKLOG_BYTES)   # images: the largest
    t0 = time.monotonic()
    interrupted = False
    writer = sink = None
    with open_session(zenoh_options) as session:
        sub = session.declare_subscriber(keyexpr, inbox)
        info = _query_info(session, keys)
        log.info("recording %s into %s (Ctrl-C or SIGTERM stops; the file is finalised)", keyexpr, out)
        try:
            while (duration is None or time.monotonic() - t0 < duration) and not stop.is_set():
                try:
                    _, sample = inbox.get(timeout=0.05)
                except queue.Empty:
                    continue
                if writer is None:
                    # the file starts with the first message: its metadata can then use the first state
                    first = _first_state(sample, keys)
                    writer = RecordingWriter(out, _run_metadata(info, "zenoh", keys.robot, first,
                                                                {"keyexpr": keyexpr}), keys=keys)
                    sink = _Sink(writer, keys, auto_episode=True, drops=drops)
                sink.handle(sample)
        except KeyboardInterrupt:
            interrupted = True
        finally:
            interrupted = interrupted or getattr(stop, "signal", None) is not None     # a SignalStop's
            sub.undeclare()
            if writer is None:     # nothing arrived: still a valid (empty) recording
                writer = RecordingWriter(out, _run_metadata(info, "zenoh", keys.robot, None, {"keyexpr": keyexpr}),
                                         keys=keys)
                sink = _Sink(writer, keys, auto_episode=True, drops=drops)
            while True:            # what is already queued belongs to the recording
                try:
                    sink.handle(inbox.get_nowait()[1])
                except queue.Empty:
                    break
            sink.close()
            writer.close()
    return LiveSummary(out, "zenoh", keyexpr, time.monotonic() - t0, writer.message_count, sink.states,
                       sink.complete, sink.aborted, drops.counts(), interrupted)


def _first_state(sample: zenoh.Sample, keys: Keys) -> RobotState | None:
    key = str(sample.key_expr)
    if key != keys.state:
        return None
    try:
        return RobotState.decode(sample.payload.to_bytes(), key)
    except MessageError:
        return None
