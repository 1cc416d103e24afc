"""Faces: adapters at the edge of a node (the Foxglove live view, the robot's ROS 2 node), over the same
messages and limits as the JSON bus (DESIGN §6). A face is fed every published state in O(1) and does
its work in threads of its own; commands it takes in go through the node's one command path."""

from __future__ import annotations

import threading
from typing import Any, Callable, Protocol

import numpy as np
import zenoh

from sim.bus.messages import RobotState


class Face(Protocol):
    """An adapter at the edge (a live view, a ROS 2 node, a recorder) fed with every state of a node.

    A face that answers states itself (the ROS 2 one) may also have ``listening() -> bool``: lockstep
    then waits for it as for a subscriber of the JSON states."""

    def on_tick(self, state: RobotState, push: np.ndarray) -> None:
        """Called in the tick thread as each state is published: hand over, O(1), never block."""

    def close(self) -> None: ...


# (session, node: sim.node.RobotNode, stop) -> an opened face; a face whose worker keeps dying sets
# ``stop``. The node is typed Any: faces sit below the node (it imports them), never the other way.
FaceFactory = Callable[[zenoh.Session, Any, threading.Event], Face]


class FaceDied(RuntimeError):
    """A face's worker kept dying, so the robot stopped (the message says which and why)."""
