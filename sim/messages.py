"""Every message of the system, defined once.

The JSON schema an MCAP channel registers is the schema of the zenoh payload on the matching key
(zenoh key ``panda/state`` <-> MCAP topic ``/panda/state``). Payloads are JSON, timestamps
``{sec, nsec}``. Where Foxglove has a well-known schema (``foxglove.JointStates``,
``foxglove.PoseInFrame``, ``foxglove.FrameTransforms``, ``foxglove.Log``) we emit exactly that shape
so recordings open in Foxglove; our own schemas are named ``lfd.*`` and documented here.

Decoding never raises anything but :class:`MessageError`, whose text names the key and the problem:
a malformed message from the network is a user-visible event, not a traceback.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar, Sequence

DEFAULT_ROBOT = "panda"
WORLD_FRAME = "world"
EE_FRAME = "panda_grasptarget"


class MessageError(ValueError):
    """A payload that is not a valid message of the expected schema."""


# ---------------------------------------------------------------- keys and topics
@dataclass(frozen=True)
class Keys:
    """zenoh key expressions of one robot; MCAP topics are the same with a leading '/'."""

    robot: str = DEFAULT_ROBOT

    @property
    def state(self) -> str:
        return f"{self.robot}/state"

    @property
    def cmd_ee_velocity(self) -> str:
        return f"{self.robot}/cmd/ee_velocity"

    @property
    def wrench_external(self) -> str:
        return f"{self.robot}/wrench/external"

    @property
    def episode(self) -> str:
        return f"{self.robot}/episode"

    @property
    def policy_info(self) -> str:
        return f"{self.robot}/policy/info"

    @property
    def policy_model(self) -> str:
        return f"{self.robot}/policy/model"

    @property
    def alive(self) -> str:
        return f"{self.robot}/alive"

    # topics only recorded to MCAP (derived for Foxglove's panels)
    @property
    def joint_states(self) -> str:
        return f"{self.robot}/joint_states"

    @property
    def ee_pose(self) -> str:
        return f"{self.robot}/ee_pose"

    @property
    def ee_twist(self) -> str:
        return f"{self.robot}/ee_twist"


def topic(key: str) -> str:
    """MCAP topic of a zenoh key."""
    return "/" + key.lstrip("/")


TF_TOPIC = "/tf"
EPISODES_TOPIC = "/episodes"
LOG_TOPIC = "/log"


# ---------------------------------------------------------------- schema pieces
def _time_schema() -> dict:
    return {
        "type": "object",
        "title": "time",
        "properties": {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
        },
        "required": ["sec", "nsec"],
    }


def _vec3_schema(title: str = "foxglove.Vector3") -> dict:
    return {
        "title": title,
        "type": "object",
        "properties": {k: {"type": "number"} for k in "xyz"},
        "required": list("xyz"),
    }


def _quat_schema() -> dict:
    return {
        "title": "foxglove.Quaternion",
        "type": "object",
        "properties": {k: {"type": "number"} for k in "xyzw"},
        "required": list("xyzw"),
    }


def _number_array() -> dict:
    return {"type": "array", "items": {"type": "number"}}


def stamp(t: float) -> dict:
    """Seconds -> ``{sec, nsec}`` (non-negative, as Foxglove requires)."""
    if not math.isfinite(t) or t < 0:
        raise MessageError(f"timestamp must be finite and >= 0, got {t}")
    sec = int(t)
    nsec = int(round((t - sec) * 1e9))
    if nsec >= 1_000_000_000:
        sec, nsec = sec + 1, nsec - 1_000_000_000
    return {"sec": sec, "nsec": nsec}


def unstamp(d: Any, where: str = "timestamp") -> float:
    try:
        sec, nsec = d["sec"], d["nsec"]
    except (TypeError, KeyError):
        raise MessageError(f"{where}: expected {{sec, nsec}}, got {d!r:.80}") from None
    if not (isinstance(sec, int) and isinstance(nsec, int)) or sec < 0 or not 0 <= nsec < 1_000_000_000:
        raise MessageError(f"{where}: bad time {d!r:.80}")
    return sec + nsec * 1e-9


def vec3(v: Sequence[float]) -> dict:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def quat(q: Sequence[float]) -> dict:
    """PyBullet order (x, y, z, w) -> Foxglove quaternion."""
    return {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}


def _finite_list(d: Any, keys: str, where: str) -> list[float]:
    try:
        out = [float(d[k]) for k in keys]
    except (TypeError, KeyError, ValueError):
        raise MessageError(f"{where}: expected an object with {', '.join(keys)}") from None
    if not all(math.isfinite(x) for x in out):
        raise MessageError(f"{where}: non-finite value in {out}")
    return out


def _finite_array(a: Any, where: str, n: int | None = None) -> list[float]:
    if not isinstance(a, list):
        raise MessageError(f"{where}: expected an array")
    try:
        out = [float(x) for x in a]
    except (TypeError, ValueError):
        raise MessageError(f"{where}: expected numbers") from None
    if not all(math.isfinite(x) for x in out):
        raise MessageError(f"{where}: non-finite value")
    if n is not None and len(out) != n:
        raise MessageError(f"{where}: expected {n} values, got {len(out)}")
    return out


def _get(d: dict, key: str, where: str) -> Any:
    if not isinstance(d, dict) or key not in d:
        raise MessageError(f"{where}: missing field '{key}'")
    return d[key]


# ---------------------------------------------------------------- our messages
class Message:
    """Base of the ``lfd.*`` dataclass messages: JSON in and out, one schema each."""

    SCHEMA_NAME: ClassVar[str]
    SCHEMA: ClassVar[dict]

    def to_json(self) -> dict:  # pragma: no cover - every subclass overrides
        raise NotImplementedError

    @classmethod
    def from_json(cls, d: Any) -> "Message":  # pragma: no cover
        raise NotImplementedError

    def encode(self) -> bytes:
        return json.dumps(self.to_json(), separators=(",", ":")).encode()

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview | str, key: str = "") -> "Message":
        """Parse a payload; any problem becomes a :class:`MessageError` naming ``key``."""
        where = key or cls.SCHEMA_NAME
        try:
            d = json.loads(bytes(payload) if not isinstance(payload, str) else payload)
        except (ValueError, UnicodeDecodeError) as e:
            raise MessageError(f"{where}: not JSON ({e.__class__.__name__})") from None
        try:
            return cls.from_json(d)
        except MessageError as e:
            raise MessageError(f"{where}: {e}") from None


@dataclass
class RobotState(Message):
    """``lfd.RobotState`` on ``panda/state``: what the robot publishes every control tick.

    Positions in metres (world frame, Z up), orientation quaternion (x, y, z, w), twist in m/s and
    rad/s, joints in rad, rad/s, N·m. ``seq`` counts ticks from 0; a command answering this state
    carries the same ``seq``.
    """

    t: float
    seq: int
    joint_names: list[str]
    q: list[float]
    dq: list[float]
    tau: list[float]
    ee_position: list[float]
    ee_orientation: list[float]
    ee_linear_velocity: list[float]
    ee_angular_velocity: list[float]
    frame_id: str = WORLD_FRAME

    SCHEMA_NAME: ClassVar[str] = "lfd.RobotState"
    SCHEMA: ClassVar[dict] = {
        "title": "lfd.RobotState",
        "description": "Robot state published each control tick.",
        "type": "object",
        "properties": {
            "timestamp": _time_schema(),
            "seq": {"type": "integer", "minimum": 0},
            "frame_id": {"type": "string"},
            "joints": {
                "type": "object",
                "properties": {
                    "name": {"type": "array", "items": {"type": "string"}},
                    "position": _number_array(),
                    "velocity": _number_array(),
                    "effort": _number_array(),
                },
                "required": ["name", "position", "velocity", "effort"],
            },
            "ee_pose": {
                "type": "object",
                "properties": {"position": _vec3_schema(), "orientation": _quat_schema()},
                "required": ["position", "orientation"],
            },
            "ee_twist": {
                "type": "object",
                "properties": {"linear": _vec3_schema(), "angular": _vec3_schema()},
                "required": ["linear", "angular"],
            },
        },
        "required": ["timestamp", "seq", "frame_id", "joints", "ee_pose", "ee_twist"],
    }

    def to_json(self) -> dict:
        return {
            "timestamp": stamp(self.t),
            "seq": int(self.seq),
            "frame_id": self.frame_id,
            "joints": {
                "name": list(self.joint_names),
                "position": [float(x) for x in self.q],
                "velocity": [float(x) for x in self.dq],
                "effort": [float(x) for x in self.tau],
            },
            "ee_pose": {"position": vec3(self.ee_position), "orientation": quat(self.ee_orientation)},
            "ee_twist": {"linear": vec3(self.ee_linear_velocity), "angular": vec3(self.ee_angular_velocity)},
        }

    @classmethod
    def from_json(cls, d: Any) -> "RobotState":
        seq = _get(d, "seq", "state")
        if not isinstance(seq, int) or seq < 0:
            raise MessageError(f"seq must be a non-negative integer, got {seq!r:.40}")
        joints = _get(d, "joints", "state")
        names = _get(joints, "name", "joints")
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise MessageError("joints.name: expected an array of strings")
        n = len(names)
        pose, twist = _get(d, "ee_pose", "state"), _get(d, "ee_twist", "state")
        frame = _get(d, "frame_id", "state")
        if not isinstance(frame, str):
            raise MessageError("frame_id: expected a string")
        return cls(
            t=unstamp(_get(d, "timestamp", "state")),
            seq=seq,
            joint_names=names,
            q=_finite_array(_get(joints, "position", "joints"), "joints.position", n),
            dq=_finite_array(_get(joints, "velocity", "joints"), "joints.velocity", n),
            tau=_finite_array(_get(joints, "effort", "joints"), "joints.effort", n),
            ee_position=_finite_list(_get(pose, "position", "ee_pose"), "xyz", "ee_pose.position"),
            ee_orientation=_finite_list(_get(pose, "orientation", "ee_pose"), "xyzw", "ee_pose.orientation"),
            ee_linear_velocity=_finite_list(_get(twist, "linear", "ee_twist"), "xyz", "ee_twist.linear"),
            ee_angular_velocity=_finite_list(_get(twist, "angular", "ee_twist"), "xyz", "ee_twist.angular"),
            frame_id=frame,
        )


@dataclass
class VelocityCommand(Message):
    """``lfd.VelocityCommand`` on ``panda/cmd/ee_velocity``: a commanded end-effector twist.

    ``seq`` is the ``seq`` of the state it answers (lockstep matching, latency measurement);
    teleoperation tools may send their own counter. ``source`` names the publisher so that a
    second, unknown publisher on the key can be reported. Angular velocity defaults to zero: the
    impedance controller then holds the current orientation.
    """

    t: float
    seq: int
    linear: list[float]
    angular: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    source: str = ""
    frame_id: str = WORLD_FRAME

    SCHEMA_NAME: ClassVar[str] = "lfd.VelocityCommand"
    SCHEMA: ClassVar[dict] = {
        "title": "lfd.VelocityCommand",
        "description": "Commanded end-effector twist (m/s, rad/s) in frame_id.",
        "type": "object",
        "properties": {
            "timestamp": _time_schema(),
            "seq": {"type": "integer", "minimum": 0},
            "source": {"type": "string"},
            "frame_id": {"type": "string"},
            "linear": _vec3_schema(),
            "angular": _vec3_schema(),
        },
        "required": ["timestamp", "seq", "source", "frame_id", "linear", "angular"],
    }

    def to_json(self) -> dict:
        return {
            "timestamp": stamp(self.t),
            "seq": int(self.seq),
            "source": self.source,
            "frame_id": self.frame_id,
            "linear": vec3(self.linear),
            "angular": vec3(self.angular),
        }

    @classmethod
    def from_json(cls, d: Any) -> "VelocityCommand":
        seq = _get(d, "seq", "command")
        if not isinstance(seq, int) or seq < 0:
            raise MessageError(f"seq must be a non-negative integer, got {seq!r:.40}")
        source, frame = d.get("source", ""), d.get("frame_id", WORLD_FRAME)
        if not isinstance(source, str) or not isinstance(frame, str):
            raise MessageError("source and frame_id must be strings")
        angular = d.get("angular", {"x": 0.0, "y": 0.0, "z": 0.0})
        return cls(
            t=unstamp(_get(d, "timestamp", "command")),
            seq=seq,
            linear=_finite_list(_get(d, "linear", "command"), "xyz", "linear"),
            angular=_finite_list(angular, "xyz", "angular"),
            source=source,
            frame_id=frame,
        )


@dataclass
class WrenchStamped(Message):
    """``lfd.WrenchStamped`` on ``panda/wrench/external``: a force on the end effector.

    ``source`` says who applied it: ``teacher`` (the virtual hand while teaching), ``push``
    (a scripted disturbance; ``label`` names the push), or an outside tool's name.
    """

    t: float
    force: list[float]
    torque: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    source: str = "push"
    label: str = ""
    frame_id: str = WORLD_FRAME

    SCHEMA_NAME: ClassVar[str] = "lfd.WrenchStamped"
    SCHEMA: ClassVar[dict] = {
        "title": "lfd.WrenchStamped",
        "description": "External wrench at the end effector (N, N·m), world frame.",
        "type": "object",
        "properties": {
            "timestamp": _time_schema(),
            "frame_id": {"type": "string"},
            "source": {"type": "string"},
            "label": {"type": "string"},
            "force": _vec3_schema(),
            "torque": _vec3_schema(),
        },
        "required": ["timestamp", "frame_id", "source", "label", "force", "torque"],
    }

    def to_json(self) -> dict:
        return {
            "timestamp": stamp(self.t),
            "frame_id": self.frame_id,
            "source": self.source,
            "label": self.label,
            "force": vec3(self.force),
            "torque": vec3(self.torque),
        }

    @classmethod
    def from_json(cls, d: Any) -> "WrenchStamped":
        source, label, frame = d.get("source", ""), d.get("label", ""), d.get("frame_id", WORLD_FRAME)
        if not all(isinstance(s, str) for s in (source, label, frame)):
            raise MessageError("source, label and frame_id must be strings")
        return cls(
            t=unstamp(_get(d, "timestamp", "wrench")),
            force=_finite_list(_get(d, "force", "wrench"), "xyz", "force"),
            torque=_finite_list(d.get("torque", {"x": 0, "y": 0, "z": 0}), "xyz", "torque"),
            source=source,
            label=label,
            frame_id=frame,
        )


@dataclass
class TwistInFrame(Message):
    """``lfd.TwistInFrame`` on ``/panda/ee_twist`` (MCAP): end-effector twist for plotting."""

    t: float
    linear: list[float]
    angular: list[float]
    frame_id: str = WORLD_FRAME

    SCHEMA_NAME: ClassVar[str] = "lfd.TwistInFrame"
    SCHEMA: ClassVar[dict] = {
        "title": "lfd.TwistInFrame",
        "description": "End-effector twist (m/s, rad/s) in frame_id.",
        "type": "object",
        "properties": {
            "timestamp": _time_schema(),
            "frame_id": {"type": "string"},
            "linear": _vec3_schema(),
            "angular": _vec3_schema(),
        },
        "required": ["timestamp", "frame_id", "linear", "angular"],
    }

    def to_json(self) -> dict:
        return {"timestamp": stamp(self.t), "frame_id": self.frame_id,
                "linear": vec3(self.linear), "angular": vec3(self.angular)}

    @classmethod
    def from_json(cls, d: Any) -> "TwistInFrame":
        return cls(
            t=unstamp(_get(d, "timestamp", "twist")),
            linear=_finite_list(_get(d, "linear", "twist"), "xyz", "linear"),
            angular=_finite_list(_get(d, "angular", "twist"), "xyz", "angular"),
            frame_id=str(d.get("frame_id", WORLD_FRAME)),
        )


EPISODE_EVENTS = ("start", "end", "abort")


@dataclass
class EpisodeEvent(Message):
    """``lfd.EpisodeEvent`` on ``/episodes`` (MCAP) and ``panda/episode`` (zenoh, teleoperation).

    Episode boundaries are explicit, never inferred from gaps. ``abort`` ends an episode that
    must not be used for learning (interrupted recording).
    """

    t: float
    episode: int
    event: str
    task: str = ""
    note: str = ""

    SCHEMA_NAME: ClassVar[str] = "lfd.EpisodeEvent"
    SCHEMA: ClassVar[dict] = {
        "title": "lfd.EpisodeEvent",
        "description": "Start or end of a demonstration episode.",
        "type": "object",
        "properties": {
            "timestamp": _time_schema(),
            "episode": {"type": "integer", "minimum": 0},
            "event": {"type": "string", "enum": list(EPISODE_EVENTS)},
            "task": {"type": "string"},
            "note": {"type": "string"},
        },
        "required": ["timestamp", "episode", "event", "task", "note"],
    }

    def to_json(self) -> dict:
        return {"timestamp": stamp(self.t), "episode": int(self.episode), "event": self.event,
                "task": self.task, "note": self.note}

    @classmethod
    def from_json(cls, d: Any) -> "EpisodeEvent":
        ep, ev = _get(d, "episode", "episode event"), _get(d, "event", "episode event")
        if not isinstance(ep, int) or ep < 0:
            raise MessageError(f"episode must be a non-negative integer, got {ep!r:.40}")
        if ev not in EPISODE_EVENTS:
            raise MessageError(f"event must be one of {EPISODE_EVENTS}, got {ev!r:.40}")
        task, note = d.get("task", ""), d.get("note", "")
        if not isinstance(task, str) or not isinstance(note, str):
            raise MessageError("task and note must be strings")
        return cls(t=unstamp(_get(d, "timestamp", "episode event")), episode=ep, event=ev, task=task, note=note)


LFD_MESSAGES: dict[str, type[Message]] = {
    m.SCHEMA_NAME: m for m in (RobotState, VelocityCommand, WrenchStamped, TwistInFrame, EpisodeEvent)
}


# ---------------------------------------------------------------- Foxglove's well-known shapes
# Builders return plain dicts in exactly Foxglove's published shape (tests validate them against
# the published schemas in tests/foxglove_schemas/). The schemas registered in MCAP are these:
FOXGLOVE_SCHEMAS: dict[str, dict] = {
    "foxglove.JointStates": {
        "title": "foxglove.JointStates",
        "type": "object",
        "properties": {
            "timestamp": _time_schema(),
            "joints": {
                "type": "array",
                "items": {
                    "title": "foxglove.JointState",
                    "type": "object",
                    "properties": {"name": {"type": "string"}, "position": {"type": "number"},
                                   "velocity": {"type": "number"}, "effort": {"type": "number"}},
                    "required": ["name"],
                },
            },
        },
        "required": ["timestamp", "joints"],
    },
    "foxglove.PoseInFrame": {
        "title": "foxglove.PoseInFrame",
        "type": "object",
        "properties": {
            "timestamp": _time_schema(),
            "frame_id": {"type": "string"},
            "pose": {"title": "foxglove.Pose", "type": "object",
                     "properties": {"position": _vec3_schema(), "orientation": _quat_schema()},
                     "required": ["position", "orientation"]},
        },
        "required": ["timestamp", "frame_id", "pose"],
    },
    "foxglove.FrameTransforms": {
        "title": "foxglove.FrameTransforms",
        "type": "object",
        "properties": {
            "transforms": {
                "type": "array",
                "items": {
                    "title": "foxglove.FrameTransform",
                    "type": "object",
                    "properties": {"timestamp": _time_schema(), "parent_frame_id": {"type": "string"},
                                   "child_frame_id": {"type": "string"}, "translation": _vec3_schema(),
                                   "rotation": _quat_schema()},
                    "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
                },
            }
        },
        "required": ["transforms"],
    },
    "foxglove.Log": {
        "title": "foxglove.Log",
        "type": "object",
        "properties": {
            "timestamp": _time_schema(),
            "level": {"type": "integer", "minimum": 0, "maximum": 5},
            "message": {"type": "string"}, "name": {"type": "string"},
            "file": {"type": "string"}, "line": {"type": "integer", "minimum": 0},
        },
        "required": ["timestamp", "level", "message", "name", "file", "line"],
    },
}


def joint_states(t: float, names: Sequence[str], q: Sequence[float], dq: Sequence[float],
                 tau: Sequence[float]) -> dict:
    return {"timestamp": stamp(t), "joints": [
        {"name": n, "position": float(a), "velocity": float(b), "effort": float(c)}
        for n, a, b, c in zip(names, q, dq, tau)]}


def pose_in_frame(t: float, position: Sequence[float], orientation: Sequence[float],
                  frame_id: str = WORLD_FRAME) -> dict:
    return {"timestamp": stamp(t), "frame_id": frame_id,
            "pose": {"position": vec3(position), "orientation": quat(orientation)}}


def frame_transform(t: float, parent: str, child: str, translation: Sequence[float],
                    rotation: Sequence[float]) -> dict:
    return {"timestamp": stamp(t), "parent_frame_id": parent, "child_frame_id": child,
            "translation": vec3(translation), "rotation": quat(rotation)}


def frame_transforms(transforms: list[dict]) -> dict:
    return {"transforms": transforms}


LOG_LEVELS = {"debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}


def log(t: float, level: str, message: str, name: str, file: str = "", line: int = 0) -> dict:
    return {"timestamp": stamp(t), "level": LOG_LEVELS[level], "message": message, "name": name,
            "file": file, "line": int(line)}


def schema_of(name: str) -> dict:
    """The JSON schema registered for a schema name (ours or Foxglove's)."""
    if name in LFD_MESSAGES:
        return LFD_MESSAGES[name].SCHEMA
    if name in FOXGLOVE_SCHEMAS:
        return FOXGLOVE_SCHEMAS[name]
    raise KeyError(f"unknown schema {name!r}")


def ee_pose_from_state(s: RobotState) -> dict:
    """The ``foxglove.PoseInFrame`` a recorder derives from a state (for Foxglove's 3-D panel)."""
    return pose_in_frame(s.t, s.ee_position, s.ee_orientation, s.frame_id)


def joint_states_from_state(s: RobotState) -> dict:
    return joint_states(s.t, s.joint_names, s.q, s.dq, s.tau)
