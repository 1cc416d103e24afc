"""The policy's ROS 2 face (``serve start --ros2``): a learned motion driving any ROS 2 robot on rmw_zenoh.

An adapter for :class:`serve.policy.PolicyNode`, not a second policy: it subscribes to the robot's
end-effector pose (``geometry_msgs/msg/PoseStamped``, default ``/<robot>/ee_pose``), hands each
sample to the node's size-capped inbox, turns it into the :class:`~sim.bus.messages.StatePose` the hot
path evaluates, and publishes the node's bounded commands as ``geometry_msgs/msg/TwistStamped``
(default ``/<robot>/cmd/ee_velocity``). Limits, watchdog (zero twists when poses stop), model swaps
and ``<robot>/policy/info`` (zenoh queryable, ``serve info``) are the node's own.

A command answers a pose: its header carries the pose's exact stamp (the robot can match it) and
``frame`` (default ``world``: the frame the model was learned in). Poses in another frame are dropped
as foreign; a sample without rmw_zenoh's attachment, CDR that is not a PoseStamped, or a pose with
non-finite or absurd values is dropped, counted and logged like any bad state.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any, Callable

import zenoh

from sim.bus import ros2
from sim.bus.messages import WORLD_FRAME, ForeignMessage, Keys, MessageError, StatePose, VelocityCommand
from sim.bus.rmw_zenoh import RosNode, attachment_of, check_node_name, check_topic, decode_attachment

STAMPS_KEPT = 256       # poses whose exact stamps a command (or the watchdog's zero) may echo


@dataclass(frozen=True)
class PolicyRosSettings:
    """``serve start --ros2``: the policy's ROS 2 node and topics (empty: derived from the robot name)."""

    domain: int = 0
    pose_topic: str = ""            # default /<robot>/ee_pose
    cmd_topic: str = ""             # default /<robot>/cmd/ee_velocity
    frame: str = WORLD_FRAME        # frame of the poses and of the commands (the model's coordinates)
    node: str = ""                  # default <robot>_policy

    def resolved(self, robot: str) -> "PolicyRosSettings":
        r = PolicyRosSettings(self.domain, self.pose_topic or f"/{robot}/ee_pose",
                              self.cmd_topic or f"/{robot}/cmd/ee_velocity", self.frame,
                              self.node or f"{robot}_policy")
        check_topic(r.pose_topic)
        check_topic(r.cmd_topic)
        check_node_name(r.node)
        if not r.frame:
            raise ValueError("--frame must name a frame (e.g. world, panda_link0)")
        return r


class PolicyRosFace:
    """Poses in, twists out, on the node's control thread (``state`` and ``send`` are never concurrent)."""

    def __init__(self, settings: PolicyRosSettings, robot: str):
        self.settings = settings.resolved(robot)
        self._stamps: dict[int, tuple[int, int]] = {}    # attachment sequence number -> the pose's (sec, nanosec)
        self._order: deque = deque()
        self._where = f"ros2:{self.settings.pose_topic}"
        self._twist = ros2.StampedCdr(6, self.settings.frame)      # the commands' fixed CDR layout

    def open(self, session: zenoh.Session, keys: Keys, deliver: Callable[[Any], None]) -> list[Any]:
        s = self.settings
        self.node = RosNode(session, s.node, "/", s.domain)
        self._pub = self.node.publisher(s.cmd_topic, ros2.TWIST_STAMPED)
        self.node.subscription(s.pose_topic, ros2.POSE_STAMPED, deliver)
        return [self]                              # undeclare(): the node and its entities

    def undeclare(self) -> None:
        self.node.close()

    def state(self, sample: zenoh.Sample, max_payload: int) -> StatePose:
        """One untrusted pose -> the state the policy answers; raises only ``MessageError``. The CDR is read
        in its fixed layout (:func:`sim.bus.ros2.read_stamped`), no message object made."""
        s = self.settings
        where = self._where
        att = decode_attachment(attachment_of(sample), where)
        stamp, frame, v = ros2.read_stamped(sample.payload.to_bytes(), 7, ros2.POSE_STAMPED, where, max_payload)
        if frame != s.frame:
            raise ForeignMessage(f"{where}: a pose in frame {frame[:60]!r} (expected {s.frame!r})")
        if att.sequence < 0:
            raise MessageError(f"{where}: attachment sequence number {att.sequence} < 0")
        self._stamps[att.sequence] = stamp
        self._order.append(att.sequence)
        if len(self._order) > STAMPS_KEPT:
            self._stamps.pop(self._order.popleft(), None)
        return StatePose(stamp[0] + stamp[1] * 1e-9, att.sequence, (v[0], v[1], v[2]), WORLD_FRAME)

    def encode(self, cmd: VelocityCommand) -> bytes:
        """The TwistStamped answering ``cmd``'s pose: its exact stamp when it is one we took, else ``cmd.t``."""
        sec, nsec = self._stamps.get(cmd.seq) or ros2.stamp_of(cmd.t)
        return self._twist.encode(sec, nsec, (*cmd.linear, *cmd.angular))

    def put(self, payload: bytes) -> None:
        self._pub.put_cdr(payload)

    def send(self, cmd: VelocityCommand) -> None:
        self.put(self.encode(cmd))

    def describe(self) -> dict:
        s = self.settings
        return {"kind": "ros2", "node": self.node.fully_qualified_name if hasattr(self, "node") else None,
                "domain": s.domain, "states": s.pose_topic, "commands": s.cmd_topic, "frame": s.frame}
