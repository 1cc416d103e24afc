"""The robot's ROS 2 face (``sim run --ros2``): the simulated Panda as a ROS 2 node over rmw_zenoh.

The node (default ``/panda_sim``) publishes, at ``rate`` (default 100 Hz; every tick in lockstep):

    /<robot>/joint_states      sensor_msgs/msg/JointState      joints (rad, rad/s, N·m)
    /<robot>/ee_pose           geometry_msgs/msg/PoseStamped   end effector in ``world``
    /<robot>/ee_twist          geometry_msgs/msg/TwistStamped  end-effector twist in ``world``
    /<robot>/wrench/external   geometry_msgs/msg/WrenchStamped the push acting on the end effector (N)
    /tf                        tf2_msgs/msg/TFMessage          world -> panda_grasptarget
    /clock                     rosgraph_msgs/msg/Clock         simulation time (``use_sim_time:=true``)

Stamps are simulation time. It subscribes to

    /<robot>/cmd/ee_velocity   geometry_msgs/msg/TwistStamped  end-effector twist in ``world`` (a policy)
    /cmd_vel                   geometry_msgs/msg/Twist         the same, from teleop_twist_keyboard & co.

An adapter at the edge, not a second robot: the tick thread only hands over the newest state and
push force (:meth:`RobotRosFace.on_tick`, one assignment: a :class:`sim.faces.Face`); CDR encoding and publishing happen in this
face's own thread. Commands take the robot's own command path: each valid ROS command becomes a
``lfd.VelocityCommand`` (source ``ros2:<topic>``) put on ``<robot>/cmd/ee_velocity`` *inside this
session* (``Locality.SESSION_LOCAL``: it never leaves the process), so the node's inbox, speed and
acceleration limits, deadline and ``--accept-source`` apply exactly as to any other command. A
TwistStamped whose stamp is that of a state we published answers that state (lockstep matching and
latency, as on the JSON path). A ``/cmd_vel`` Twist carries no stamp and teleop tools send one per
key press: the face repeats the newest one every ``REISSUE_S`` for ``cmd_vel_hold`` seconds.

Every sample is untrusted: queued by a size-capped :class:`~sim.bus.boundary.Inbox`, checked for
rmw_zenoh's attachment, read in its fixed CDR layout and range-checked by :mod:`sim.bus.ros2`
(:func:`~sim.bus.ros2.read_stamped`); every refusal is counted in the node's
:class:`~sim.bus.boundary.DropLog` (reasons ``attachment``, ``malformed``, ``foreign``). The six state
messages are written in their fixed layouts too (six ``struct.pack`` calls a state, no message objects).
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import zenoh

from sim.bus import ros2
from sim.bus.boundary import DropLog, Inbox
from sim.bus.messages import EE_FRAME, WORLD_FRAME, ForeignMessage, Keys, MessageError, RobotState, VelocityCommand
from sim.bus.rmw_zenoh import Qos, RosNode, attachment_of, check_node_name, decode_attachment
from sim.bus.transport import json_encoding
from sim.supervisor import supervise

log = logging.getLogger("sim.faces.ros2")
REISSUE_S = 0.02            # s between repetitions of a held /cmd_vel command (below the node's deadline)
YIELD_S = 50e-6             # real time: a pause between two messages, so the 1 kHz loop's callbacks get the GIL
REPUBLISH_S = 0.05          # lockstep: s after which an unanswered state is sent again (it or its answer was lost)
ANSWERABLE = 1024           # published states whose stamps a TwistStamped may answer
NON_TICK_SEQ = 2**62        # seq of commands that answer no state (teleop): never a tick's seq


@dataclass(frozen=True)
class Ros2Settings:
    """``sim run --ros2``: where and how the robot appears in the ROS 2 graph."""

    domain: int = 0
    rate: float = 100.0                 # Hz of the published topics (real time)
    node: str = ""                      # default "<robot>_sim"
    namespace: str = "/"
    cmd_vel_hold: float = 0.5           # s a /cmd_vel Twist stays in force (repeated)
    cmd_vel_topic: str = "/cmd_vel"

    def __post_init__(self) -> None:
        if not (self.rate > 0 and self.cmd_vel_hold >= 0):
            raise ValueError(f"--ros-rate must be > 0 and --cmd-vel-hold >= 0, got {self.rate}, {self.cmd_vel_hold}")
        if self.node:
            check_node_name(self.node)


class RobotRosFace:
    """The ROS 2 node of one robot on an open session; ``start``, then :meth:`publish` from the tick thread."""

    name = "ros2"          # its statistics in the node's summary

    def __init__(self, session: zenoh.Session, keys: Keys, settings: Ros2Settings, drops: DropLog,
                 max_payload: int, every_tick: bool):
        self.session, self.keys, self.settings, self.drops = session, keys, settings, drops
        self.every_tick = every_tick
        r = "/" + keys.robot
        self.topics = {"joint_states": f"{r}/joint_states", "ee_pose": f"{r}/ee_pose",
                       "ee_twist": f"{r}/ee_twist", "wrench": f"{r}/wrench/external", "tf": "/tf",
                       "clock": "/clock", "cmd": f"{r}/cmd/ee_velocity", "cmd_vel": settings.cmd_vel_topic}
        self._inbox = Inbox(drops, max_bytes=max_payload, size_of=lambda item: len(item[1].payload),
                            key_of=lambda item: str(item[1].key_expr))
        self._newest: tuple[RobotState, np.ndarray] | None = None
        self._fresh = threading.Event()
        self._answers: dict[tuple[int, int], tuple[int, float]] = {}
        self._answer_order: deque = deque()
        self._held: tuple[VelocityCommand, float] | None = None     # newest /cmd_vel command, arrival
        self._other_seq = itertools.count(NON_TICK_SEQ + 1)    # thread-safe: two threads draw from it
        self._stop = threading.Event()
        self.fatal: str | None = None
        self.counts = {"published": 0, "commands": {}, "reissued": 0}
        self.node: RosNode | None = None
        self._messages: _StateCdr | None = None          # the publish thread's own
        self._pose = ros2.StampedCdr(7, WORLD_FRAME)       # the tick thread's own (on_tick)

    # ------------------------------------------------------------------ lifecycle
    def start(self, on_fatal: Any = None) -> "RobotRosFace":
        s, t = self.settings, self.topics
        self.node = RosNode(self.session, s.node or f"{self.keys.robot}_sim", s.namespace, s.domain)
        n = self.node
        self._pubs = {
            "joint_states": n.publisher(t["joint_states"], ros2.JOINT_STATE),
            "ee_pose": n.publisher(t["ee_pose"], ros2.POSE_STAMPED),
            "ee_twist": n.publisher(t["ee_twist"], ros2.TWIST_STAMPED),
            "wrench": n.publisher(t["wrench"], ros2.WRENCH_STAMPED),
            "tf": n.publisher(t["tf"], ros2.TF_MESSAGE, Qos(depth=100)),     # tf2_ros' TF publisher depth
            "clock": n.publisher(t["clock"], ros2.CLOCK),
        }
        for name, typename in (("cmd", ros2.TWIST_STAMPED), ("cmd_vel", ros2.TWIST)):
            n.subscription(t[name], typename, lambda smp, name=name: self._inbox((name, smp)))
        # the robot's own command key, delivered inside this session only
        self._cmd_pub = self.session.declare_publisher(
            self.keys.cmd_ee_velocity, encoding=json_encoding(VelocityCommand.SCHEMA_NAME),
            allowed_destination=zenoh.Locality.SESSION_LOCAL)

        def died(reason: str) -> None:
            self.fatal = reason
            log.critical("ROS 2 face stopped: %s", reason)
            self._stop.set()
            if on_fatal is not None:
                on_fatal(reason)

        self._threads = [supervise(self._publish_loop, "ros2-publish", self._stop, died),
                         supervise(self._command_loop, "ros2-commands", self._stop, died)]
        log.info("ROS 2 node %s on domain %d: %s at %s, commands on %s and %s", n.fully_qualified_name, s.domain,
                 ", ".join(t[k] for k in self._pubs), "every tick" if self.every_tick else f"{s.rate:g} Hz",
                 t["cmd"], t["cmd_vel"])
        return self

    def close(self) -> None:
        self._stop.set()
        self._inbox.close()
        self._fresh.set()
        for th in getattr(self, "_threads", []):
            th.join(timeout=2.0)
        try:
            if hasattr(self, "_cmd_pub"):
                self._cmd_pub.undeclare()
        except Exception:   # already gone with the session
            pass
        if self.node is not None:
            self.node.close()

    # ------------------------------------------------------------------ the tick thread's side: O(1)
    def on_tick(self, state: RobotState, force: np.ndarray) -> None:
        """Hand over the newest state and push force (called by the tick thread; never blocks).

        At the tick rate (lockstep, or ``rate`` >= the tick rate) the pose a ROS 2 policy answers goes out
        from here, right after the JSON state: one ``struct.pack`` and a put that never blocks (congestion
        control DROP), so a 1 kHz ROS 2 loop's latency holds no thread hand-over; the other five topics
        follow from the face's thread."""
        self._newest = (state, force)
        if self.every_tick:
            self._put_pose(state)
            self._fresh.set()

    def _put_pose(self, state: RobotState) -> None:
        stamp = ros2.stamp_of(state.t)
        self._remember(stamp, state)
        p, o = state.ee_position, state.ee_orientation
        self._pubs["ee_pose"].put_cdr(self._pose.encode(stamp[0], stamp[1], (*p, *o)))

    def listening(self) -> bool:
        """Someone subscribes to one of our state topics (lockstep waits for that before ticking)."""
        return any(self._pubs[k].matched for k in ("ee_pose", "joint_states", "tf"))

    # ------------------------------------------------------------------ publishing
    def _publish_loop(self) -> None:
        from sim.pacer import Pacer

        pacer = None if self.every_tick else Pacer(1.0 / self.settings.rate)
        last, sent = None, 0.0
        while not self._stop.is_set():
            if pacer is None:
                if self._fresh.wait(REISSUE_S):
                    self._fresh.clear()
            else:
                pacer.wait()
            item = self._newest
            # lockstep: the tick waits for the answer to this state; if it has waited long, send the state again
            again = pacer is None and time.monotonic() - sent > REPUBLISH_S
            if item is not None and (item is not last or again):
                self._send(*item, again=item is last)
                last, sent = item, time.monotonic()
            self._reissue()

    def _remember(self, stamp: tuple[int, int], state: RobotState) -> None:
        """The stamp a TwistStamped answering this state will carry (the tick's or this face's thread;
        one consumer, the command thread: dict operations are atomic)."""
        if stamp not in self._answers:
            self._answers[stamp] = (state.seq, state.t)
            self._answer_order.append(stamp)
            if len(self._answer_order) > ANSWERABLE:
                self._answers.pop(self._answer_order.popleft(), None)

    def _send(self, state: RobotState, force: np.ndarray, again: bool = False) -> None:
        m = self._messages
        if m is None or m.joint_names != state.joint_names:
            m = self._messages = _StateCdr(list(state.joint_names))
        stamp = ros2.stamp_of(state.t)
        self._remember(stamp, state)
        for i, (name, payload) in enumerate(m.encode(stamp, state, force)):
            if name == "ee_pose" and self.every_tick and not again:
                continue                  # the tick thread sent it (on_tick)
            if i and not self.every_tick:
                # encoding holds the GIL: short slices, so the robot's tick and its zenoh callbacks are not held
                # up by a whole burst (lockstep: the tick waits for us anyway)
                time.sleep(YIELD_S)
            self._pubs[name].put_cdr(payload)
        self.counts["published"] += 1

    def _reissue(self) -> None:
        held = self._held
        if held is None:
            return
        cmd, arrived = held
        now = time.monotonic()
        if now - arrived > self.settings.cmd_vel_hold:
            self._held = None
            return
        if now - getattr(self, "_last_reissue", 0.0) >= REISSUE_S:
            self._last_reissue = now
            self._put(VelocityCommand(t=self._now(), seq=self._next_other(), linear=cmd.linear, angular=cmd.angular,
                                      source=cmd.source, frame_id=cmd.frame_id))
            self.counts["reissued"] += 1

    # ------------------------------------------------------------------ commands
    def _command_loop(self) -> None:
        for name, sample in self._inbox.until(self._stop):
            cmd = self._command(name, sample)
            if cmd is None:
                continue
            self._put(cmd)
            self.counts["commands"][name] = self.counts["commands"].get(name, 0) + 1
            if name == "cmd_vel":
                self._held = (cmd, time.monotonic())
                self._last_reissue = time.monotonic()

    def _command(self, name: str, sample: zenoh.Sample) -> VelocityCommand | None:
        """One untrusted ROS command -> the robot's command, or None (dropped, counted, logged). The CDR is
        read in its fixed layout (:mod:`sim.bus.ros2`), values range-checked there."""
        topic = self.topics[name]
        where = f"ros2:{topic}"
        max_bytes = self._inbox.max_bytes
        try:
            decode_attachment(attachment_of(sample), where)
            payload = sample.payload.to_bytes()
            if name == "cmd_vel":
                v = ros2.read_doubles(payload, 6, ros2.TWIST, where, max_bytes)
                seq, t = self._next_other(), self._now()
            else:
                stamp, frame, v = ros2.read_stamped(payload, 6, ros2.TWIST_STAMPED, where, max_bytes)
                if frame not in ("", WORLD_FRAME):
                    raise ForeignMessage(f"a twist in frame {frame[:60]!r}; this robot takes end-effector "
                                         f"twists in {WORLD_FRAME!r}")
                answer = self._answers.get(stamp)
                seq, t = answer if answer is not None else (self._next_other(), self._now())
        except MessageError as e:
            self.drops.drop(e.reason, str(e) if str(e).startswith(where) else f"{where}: {e}")
            return None
        return VelocityCommand(t=t, seq=seq, linear=list(v[:3]), angular=list(v[3:]), source=where,
                               frame_id=WORLD_FRAME)

    def _put(self, cmd: VelocityCommand) -> None:
        self._cmd_pub.put(cmd.encode())

    def _now(self) -> float:
        item = self._newest
        return item[0].t if item is not None else 0.0

    def _next_other(self) -> int:
        return next(self._other_seq)

    def stats(self) -> dict:
        n = self.node
        return {"node": n.fully_qualified_name if n else None, "domain": self.settings.domain,
                "rate_hz": None if self.every_tick else self.settings.rate, **self.counts, "fatal": self.fatal}


class _StateCdr:
    """The six messages of a state in their fixed CDR layouts (:mod:`sim.bus.ros2`): a state is six
    ``struct.pack`` calls, all headers on one stamp. Used by the publish thread only."""

    def __init__(self, joint_names: list[str]):
        self.joint_names = joint_names
        self.pose = ros2.StampedCdr(7, WORLD_FRAME)
        self.tf = ros2.TransformCdr(WORLD_FRAME, EE_FRAME)
        self.joints = ros2.JointStateCdr(joint_names)
        self.twist = ros2.StampedCdr(6, WORLD_FRAME)
        self.wrench = ros2.StampedCdr(6, WORLD_FRAME)

    def encode(self, stamp: tuple[int, int], state: RobotState, force) -> list[tuple[str, bytes]]:
        """(topic name, CDR) in publishing order: the pose first, a policy answering it waits the least."""
        sec, nsec = stamp
        p, o = state.ee_position, state.ee_orientation
        return [("ee_pose", self.pose.encode(sec, nsec, (*p, *o))),
                ("tf", self.tf.encode(sec, nsec, p, o)),
                ("joint_states", self.joints.encode(sec, nsec, state.q, state.dq, state.tau)),
                ("ee_twist", self.twist.encode(sec, nsec, (*state.ee_linear_velocity, *state.ee_angular_velocity))),
                ("wrench", self.wrench.encode(sec, nsec, (float(force[0]), float(force[1]), float(force[2]),
                                                          0.0, 0.0, 0.0))),
                ("clock", ros2.clock_cdr(sec, nsec))]


def robot_ros_face(settings: Ros2Settings) -> Callable:
    """A :data:`sim.faces.FaceFactory`: the ROS 2 node of an in-process robot node (``sim run --ros2``);
    its death stops the robot. Publishes every tick when the node runs lockstep or at ``rate`` ≥ the
    tick rate, else at ``rate``."""
    def make(session: zenoh.Session, node: Any, stop: threading.Event) -> RobotRosFace:
        s = node.settings
        every_tick = s.lockstep or settings.rate * s.dt >= 1.0 - 1e-9
        face = RobotRosFace(session, node.keys, settings, node.drops, s.max_payload, every_tick=every_tick)
        return face.start(on_fatal=lambda _: stop.set())
    return make
