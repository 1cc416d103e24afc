"""The policy's ROS 2 face (``serve start --ros2``): a learned motion driving any ROS 2 robot on rmw_zenoh.

An adapter for :class:`serve.policy.PolicyNode`, not a second policy: it subscribes to the robot's
end-effector pose (``geometry_msgs/msg/PoseStamped``, default ``/<robot>/ee_pose``), hands each
sample to the node's size-capped inbox, turns it into the :class:`~sim.bus.messages.RobotState` the hot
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
from sim.bus.messages import WORLD_FRAME, ForeignMessage, Keys, MessageError, RobotState, VelocityCommand
from sim.bus.rmw_zenoh import RosNode, check_node_name, check_topic, take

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
        self._stamps: dict[int, Any] = {}          # attachment sequence number -> the pose's stamp
        self._order: deque = deque()

    def open(self, session: zenoh.Session, keys: Keys, deliver: Callable[[Any], None]) -> list[Any]:
        s = self.settings
        self.node = RosNode(session, s.node, "/", s.domain)
        self._pub = self.node.publisher(s.cmd_topic, ros2.TWIST_STAMPED)
        self.node.subscription(s.pose_topic, ros2.POSE_STAMPED, deliver)
        return [self]                              # undeclare(): the node and its entities

    def undeclare(self) -> None:
        self.node.close()

    def state(self, sample: zenoh.Sample, max_payload: int) -> RobotState:
        """One untrusted pose -> the state the policy answers; raises only ``MessageError``."""
        s = self.settings
        where = f"ros2:{s.pose_topic}"
        msg, att = take(sample, ros2.POSE_STAMPED, where, max_payload)
        try:
            if msg.header.frame_id != s.frame:
                raise ForeignMessage(f"a pose in frame {msg.header.frame_id[:60]!r} (expected {s.frame!r})")
            if att.sequence < 0:
                raise MessageError(f"attachment sequence number {att.sequence} < 0")
            t = ros2.seconds(msg.header.stamp, "header.stamp")
            position = ros2.vec3(msg.pose.position, "pose.position")
            orientation = ros2.quat(msg.pose.orientation, "pose.orientation")
        except MessageError as e:
            raise type(e)(f"{where}: {e}") from None
        self._stamps[att.sequence] = msg.header.stamp
        self._order.append(att.sequence)
        if len(self._order) > STAMPS_KEPT:
            self._stamps.pop(self._order.popleft(), None)
        return RobotState(t=t, seq=att.sequence, joint_names=[], q=[], dq=[], tau=[], ee_position=position,
                          ee_orientation=orientation, ee_linear_velocity=[0.0, 0.0, 0.0],
                          ee_angular_velocity=[0.0, 0.0, 0.0], frame_id=WORLD_FRAME)

    def send(self, cmd: VelocityCommand) -> None:
        self._pub.put(ros2.twist_stamped(cmd.t, self.settings.frame, cmd.linear, cmd.angular,
                                         stamp=self._stamps.get(cmd.seq)))

    def describe(self) -> dict:
        s = self.settings
        return {"kind": "ros2", "node": self.node.fully_qualified_name if hasattr(self, "node") else None,
                "domain": s.domain, "states": s.pose_topic, "commands": s.cmd_topic, "frame": s.frame}
