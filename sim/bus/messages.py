"""Every message of the system, defined once.

The JSON schema an MCAP channel registers is the schema of the zenoh payload on the matching key
(zenoh key ``panda/state`` <-> MCAP topic ``/panda/state``). Payloads are JSON, timestamps
``{sec, nsec}``. Where Foxglove has a well-known schema (``foxglove.JointStates``,
``foxglove.PoseInFrame``, ``foxglove.FrameTransforms``, ``foxglove.Log``) we emit exactly that shape
so recordings open in Foxglove; our own schemas are named ``lfd.*`` and documented here.

Decoding never raises anything but :class:`MessageError`, whose text names the key and the problem:
a malformed message from the network is a user-visible event, not a traceback. Payloads are untrusted:
:func:`parse_json` caps their size before parsing and bounds their nesting; the typed readers
(:func:`number`, :func:`integer`, :func:`string`) accept only JSON values of the right type and a sane
magnitude — the one boundary every face of the system (zenoh, WebSocket, MCAP) decodes through.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Annotated, Any, ClassVar, Sequence

import msgspec

DEFAULT_ROBOT = "panda"
WORLD_FRAME = "world"
EE_FRAME = "panda_grasptarget"


class MessageError(ValueError):
    """A payload that is not a valid message of the expected schema.

    ``reason`` is the drop counter it goes to (:class:`~sim.bus.boundary.DropLog`); subclasses name theirs."""

    reason: ClassVar[str] = "malformed"


class ForeignMessage(MessageError):
    """A well-formed message that is not for us: another schema, another frame."""

    reason: ClassVar[str] = "foreign"


# ---------------------------------------------------------------- keys and topics
SAMPLED_STATE_EVERY = 20             # ticks between two states on ``Keys.state_sampled``


@dataclass(frozen=True)
class Keys:
    """zenoh key expressions of one robot; MCAP topics are the same with a leading '/'."""

    robot: str = DEFAULT_ROBOT

    @property
    def state(self) -> str:
        return f"{self.robot}/state"

    @property
    def state_sampled(self) -> str:
        """Every ``SAMPLED_STATE_EVERY``-th state (50 Hz at 1 kHz), the same bytes as on ``state``: for
        viewers and dashboards, which then cost the robot a send per 20 ticks, not one per tick."""
        return f"{self.robot}/state/sampled"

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
    def episode_control(self) -> str:
        """Requests to start/stop/discard an episode (``lfd.EpisodeControl``); a recorder answers on ``episode``."""
        return f"{self.robot}/episode/control"

    @property
    def cmd_push(self) -> str:
        """Pushes to apply now (``lfd.PushRequest``), bounded by the robot."""
        return f"{self.robot}/cmd/push"

    @property
    def policy_info(self) -> str:
        return f"{self.robot}/policy/info"

    @property
    def policy_model(self) -> str:
        return f"{self.robot}/policy/model"

    @property
    def alive(self) -> str:
        return f"{self.robot}/alive"

    # cameras (sim.faces.camera): images and calibrations, one pair of keys per camera
    def camera_image(self, camera: str) -> str:
        return f"{self.robot}/camera/{camera}/image"

    def camera_calibration(self, camera: str) -> str:
        return f"{self.robot}/camera/{camera}/calibration"

    @property
    def cameras(self) -> str:
        """Every camera key (a key expression)."""
        return f"{self.robot}/camera/*/*"

    def camera_of(self, key: str) -> tuple[str, str] | None:
        """``<robot>/camera/<name>/image`` -> (name, "image"), likewise "calibration"; None otherwise."""
        parts = key.lstrip("/").split("/")
        if (len(parts) == 4 and parts[0] == self.robot and parts[1] == "camera"
                and parts[3] in ("image", "calibration") and 0 < len(parts[2]) <= 64):
            return parts[2], parts[3]
        return None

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
ROBOT_DESCRIPTION_TOPIC = "/robot_description"  # the URDF (std_msgs/msg/String), for a viewer's URDF layer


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
    if not isinstance(d, dict) or "sec" not in d or "nsec" not in d:
        raise MessageError(f"{where}: expected {{sec, nsec}}")
    sec = integer(d["sec"], f"{where}.sec", hi=MAX_SEC)
    nsec = integer(d["nsec"], f"{where}.nsec", hi=1_000_000_000)
    return sec + nsec * 1e-9


def vec3(v: Sequence[float]) -> dict:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def quat(q: Sequence[float]) -> dict:
    """PyBullet order (x, y, z, w) -> Foxglove quaternion."""
    return {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}


# ---------------------------------------------------------------- the boundary: untrusted bytes -> values
# Every payload from outside (zenoh, WebSocket, MCAP) passes parse_json or a typed decoder below, which
# raise nothing but MessageError: size is capped before parsing, the number of arrays/objects (hence the
# nesting depth) is bounded before the parser sees the bytes, NaN/Infinity literals are refused (they are
# not JSON), numbers are accepted only as JSON numbers of a magnitude a double holds (no bools, no
# strings, no 10^400), strings only as valid UTF-8 (no lone surrogates). The parser is msgspec's (C):
# for the hot messages it also checks every field's type and range against a typed struct in the same
# pass (``_wire``), about ten times faster than json + Python checks.
MAX_PAYLOAD_BYTES = 256 * 1024      # default cap; a robot state is about 1 KB
MAX_CONTAINERS = 256                # arrays + objects in one payload; our messages use fewer than 20
MAX_SEC = 2**32                     # Foxglove's time is a uint32 of seconds
_INT_BOUND = 2**63
_ENCODER = msgspec.json.Encoder()   # the hot messages' structs; callers check finiteness (it writes NaN as null)
_ENCODE = json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode   # the others: never invalid JSON
_ANY = msgspec.json.Decoder()


def _bounded(payload: bytes | bytearray | memoryview | str, where: str, max_bytes: int) -> bytes | bytearray | str:
    """The payload, if within ``max_bytes`` and the container bound (checked on the raw bytes, unparsed)."""
    n = len(payload)
    if n > max_bytes:
        raise MessageError(f"{where}: payload of {n} bytes exceeds the {max_bytes}-byte cap")
    if isinstance(payload, memoryview):
        payload = payload.tobytes()
    if isinstance(payload, str):
        containers = payload.count("[") + payload.count("{")
    else:
        containers = payload.count(b"[") + payload.count(b"{")
    if containers > MAX_CONTAINERS:
        raise MessageError(f"{where}: more than {MAX_CONTAINERS} arrays/objects (nesting bound)")
    return payload


def _refusal(e: Exception, payload: bytes | bytearray | str, where: str) -> MessageError:
    """msgspec's (or a recursion) error as our one-line MessageError, naming ``where`` and the field."""
    if isinstance(e, msgspec.ValidationError):
        text, _, at = str(e).partition(" - at `$")
        field = at.rstrip("`").lstrip(".")
        if text.startswith("Number out of range") or text.startswith("Integer value out of range"):
            text = "a non-finite or out-of-range number"
        text = text.replace("`", "")
        return MessageError(f"{where}: {field + ': ' if field else ''}{text[:1].lower()}{text[1:]}")
    literal = (b"NaN", b"Infinity") if not isinstance(payload, str) else ("NaN", "Infinity")
    if isinstance(e, msgspec.DecodeError) and (literal[0] in payload or literal[1] in payload):
        return MessageError(f"{where}: NaN or Infinity is not a finite number")
    if isinstance(e, msgspec.DecodeError) and "UTF-8" in str(e) or "truncated" in str(e):
        return MessageError(f"{where}: not JSON in valid UTF-8 ({str(e)[:80]})")
    return MessageError(f"{where}: not JSON")


def parse_json(payload: bytes | bytearray | memoryview | str, where: str,
               max_bytes: int = MAX_PAYLOAD_BYTES) -> Any:
    """UTF-8 JSON bytes -> Python values, or :class:`MessageError` naming ``where`` and the problem."""
    raw = _bounded(payload, where, max_bytes)
    try:
        return _ANY.decode(raw)
    except (msgspec.MsgspecError, RecursionError, ValueError) as e:
        raise _refusal(e, raw, where) from None


def _decode_wire(decoder: msgspec.json.Decoder, payload: bytes | bytearray | memoryview | str, where: str,
                 max_bytes: int) -> Any:
    """Untrusted JSON -> the typed wire struct of ``decoder``; raises only :class:`MessageError`."""
    raw = _bounded(payload, where, max_bytes)
    try:
        return decoder.decode(raw)
    except (msgspec.MsgspecError, RecursionError, ValueError) as e:
        raise _refusal(e, raw, where) from None


def _convert(d: Any, wire: type) -> Any:
    """Already parsed JSON values (e.g. an MCAP record's) -> the wire struct, checked as by its decoder."""
    try:
        return msgspec.convert(d, wire)
    except (msgspec.MsgspecError, RecursionError, ValueError) as e:
        raise _refusal(e, "", "") from None


def _finite(values: Sequence[float], what: str) -> None:
    """Refuse to write a non-finite value (JSON has none; msgspec would write null). One sum in the
    common case; the exact test only when the sum is not finite (finite values may overflow it)."""
    if not math.isfinite(sum(values)) and not all(map(math.isfinite, values)):
        raise MessageError(f"{what}: a non-finite value cannot be encoded")


def _kind(x: Any) -> str:
    return "null" if x is None else type(x).__name__


def number(x: Any, where: str) -> float:
    """A finite JSON number as float (bools, strings and huge integers are refused)."""
    if type(x) is float:
        if math.isfinite(x):
            return x
        raise MessageError(f"{where}: non-finite value")
    if type(x) is int and -_INT_BOUND < x < _INT_BOUND:
        return float(x)
    raise MessageError(f"{where}: expected a number, got {_kind(x) if type(x) is not int else 'a huge integer'}")


def integer(x: Any, where: str, lo: int = 0, hi: int = _INT_BOUND) -> int:
    """A JSON integer in [lo, hi)."""
    if type(x) is int and lo <= x < hi:
        return x
    raise MessageError(f"{where}: expected an integer in [{lo}, {hi}), got "
                       f"{_kind(x) if type(x) is not int else 'one out of range'}")


def string(x: Any, where: str) -> str:
    if type(x) is str:
        return x
    raise MessageError(f"{where}: expected a string, got {_kind(x)}")


def _finite_list(d: Any, keys: str, where: str) -> list[float]:
    if not isinstance(d, dict):
        raise MessageError(f"{where}: expected an object with {', '.join(keys)}")
    try:
        values = [d[k] for k in keys]
    except KeyError:
        raise MessageError(f"{where}: expected an object with {', '.join(keys)}") from None
    if all(type(x) is float for x in values) and math.isfinite(sum(values)):    # the common case, fast
        return values
    return [number(x, f"{where}.{k}") for k, x in zip(keys, values)]


def _finite_array(a: Any, where: str, n: int | None = None) -> list[float]:
    if not isinstance(a, list):
        raise MessageError(f"{where}: expected an array")
    if n is not None and len(a) != n:
        raise MessageError(f"{where}: expected {n} values, got {len(a)}")
    # fast path (what our encoder writes): all floats with a finite sum, so each is finite
    if all(type(x) is float for x in a) and math.isfinite(sum(a)):
        return a
    return [number(x, where) for x in a]


def _get(d: dict, key: str, where: str) -> Any:
    if not isinstance(d, dict) or key not in d:
        raise MessageError(f"{where}: missing field '{key}'")
    return d[key]


# ---------------------------------------------------------------- wire structs of the hot messages
# The JSON shapes of lfd.RobotState, lfd.VelocityCommand and lfd.WrenchStamped as msgspec structs: the
# decoder checks every type and range in C as it parses (unknown fields are skipped; the container bound
# above keeps what it skips shallow), the encoder writes the same keys in the same order as ``to_json``.
_Finite = float                      # msgspec refuses NaN/Infinity literals and numbers out of a double's range
_Sec = Annotated[int, msgspec.Meta(ge=0, lt=MAX_SEC)]
_Nsec = Annotated[int, msgspec.Meta(ge=0, lt=1_000_000_000)]
_Seq = Annotated[int, msgspec.Meta(ge=0, le=_INT_BOUND - 1)]


class _Time(msgspec.Struct, gc=False):
    sec: _Sec
    nsec: _Nsec


class _Vec3(msgspec.Struct, gc=False, frozen=True):
    x: _Finite
    y: _Finite
    z: _Finite


class _Quat(msgspec.Struct, gc=False):
    x: _Finite
    y: _Finite
    z: _Finite
    w: _Finite


class _Joints(msgspec.Struct, gc=False):
    name: list[str]
    position: list[_Finite]
    velocity: list[_Finite]
    effort: list[_Finite]


class _Pose(msgspec.Struct, gc=False):
    position: _Vec3
    orientation: _Quat


class _Twist(msgspec.Struct, gc=False):
    linear: _Vec3
    angular: _Vec3


class _StateWire(msgspec.Struct, gc=False):
    timestamp: _Time
    seq: _Seq
    frame_id: str
    joints: _Joints
    ee_pose: _Pose
    ee_twist: _Twist


_ZERO3 = _Vec3(0.0, 0.0, 0.0)


class _CommandWire(msgspec.Struct, gc=False):
    timestamp: _Time
    seq: _Seq
    linear: _Vec3
    source: str = ""
    frame_id: str = WORLD_FRAME
    angular: _Vec3 = _ZERO3


class _CommandOut(msgspec.Struct, gc=False):     # the order to_json writes
    timestamp: _Time
    seq: int
    source: str
    frame_id: str
    linear: _Vec3
    angular: _Vec3


class _WrenchWire(msgspec.Struct, gc=False):
    timestamp: _Time
    force: _Vec3
    frame_id: str = WORLD_FRAME
    source: str = ""
    label: str = ""
    torque: _Vec3 = _ZERO3


class _WrenchOut(msgspec.Struct, gc=False):
    timestamp: _Time
    frame_id: str
    source: str
    label: str
    force: _Vec3
    torque: _Vec3


class _Position(msgspec.Struct, gc=False):
    position: _Vec3


class _StatePoseWire(msgspec.Struct, gc=False):     # the fields of _StateWire a policy reads
    timestamp: _Time
    seq: _Seq
    frame_id: str
    ee_pose: _Position


_STATE_DECODER = msgspec.json.Decoder(_StateWire)
_STATE_POSE_DECODER = msgspec.json.Decoder(_StatePoseWire)
_COMMAND_DECODER = msgspec.json.Decoder(_CommandWire)
_WRENCH_DECODER = msgspec.json.Decoder(_WrenchWire)


def _time(t: float) -> _Time:
    s = stamp(t)
    return _Time(s["sec"], s["nsec"])


def _v3(v: Sequence[float]) -> _Vec3:
    x, y, z = v
    return _Vec3(float(x), float(y), float(z))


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
        """Compact JSON; :class:`MessageError` for a value JSON cannot hold (NaN, Infinity)."""
        try:
            return _ENCODE(self.to_json()).encode()
        except ValueError as e:
            raise MessageError(f"{self.SCHEMA_NAME}: {e}") from None

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview | str, key: str = "",
               max_bytes: int = MAX_PAYLOAD_BYTES) -> "Message":
        """Parse an untrusted payload; raises nothing but :class:`MessageError` (naming ``key``)."""
        where = key or cls.SCHEMA_NAME
        d = parse_json(payload, where, max_bytes)
        try:
            return cls.from_json(d)
        except MessageError as e:
            raise MessageError(f"{where}: {e}") from None
        except Exception as e:  # the boundary's contract: a from_json slip is still only a bad message
            raise MessageError(f"{where}: malformed {cls.SCHEMA_NAME} ({type(e).__name__})") from None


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
        return cls._from_wire(_convert(d, _StateWire), "state")

    @classmethod
    def _from_wire(cls, w: _StateWire, where: str) -> "RobotState":
        j = w.joints
        n = len(j.name)
        for name, values in (("position", j.position), ("velocity", j.velocity), ("effort", j.effort)):
            if len(values) != n:
                raise MessageError(f"{where}: joints.{name}: expected {n} values (one per name), got {len(values)}")
        p, o = w.ee_pose.position, w.ee_pose.orientation
        lv, av = w.ee_twist.linear, w.ee_twist.angular
        return cls(t=w.timestamp.sec + w.timestamp.nsec * 1e-9, seq=w.seq, joint_names=j.name, q=j.position,
                   dq=j.velocity, tau=j.effort, ee_position=[p.x, p.y, p.z], ee_orientation=[o.x, o.y, o.z, o.w],
                   ee_linear_velocity=[lv.x, lv.y, lv.z], ee_angular_velocity=[av.x, av.y, av.z],
                   frame_id=w.frame_id)

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview | str, key: str = "",
               max_bytes: int = MAX_PAYLOAD_BYTES) -> "RobotState":
        where = key or cls.SCHEMA_NAME
        return cls._from_wire(_decode_wire(_STATE_DECODER, payload, where, max_bytes), where)

    def encode(self) -> bytes:
        q, dq, tau = list(map(float, self.q)), list(map(float, self.dq)), list(map(float, self.tau))
        p, o = _v3(self.ee_position), self.ee_orientation
        lv, av = _v3(self.ee_linear_velocity), _v3(self.ee_angular_velocity)
        o = _Quat(float(o[0]), float(o[1]), float(o[2]), float(o[3]))
        if not math.isfinite(sum(q) + sum(dq) + sum(tau) + p.x + p.y + p.z + o.x + o.y + o.z + o.w + lv.x + lv.y
                             + lv.z + av.x + av.y + av.z):
            _finite(q + dq + tau + [p.x, p.y, p.z, o.x, o.y, o.z, o.w, lv.x, lv.y, lv.z, av.x, av.y, av.z],
                    self.SCHEMA_NAME)
        return _ENCODER.encode(_StateWire(_time(self.t), int(self.seq), self.frame_id,
                                          _Joints(list(self.joint_names), q, dq, tau), _Pose(p, o), _Twist(lv, av)))


class StatePose(msgspec.Struct, frozen=True, gc=False):
    """What a policy reads of an ``lfd.RobotState``: when (``t`` in s, ``seq``), where the end effector is
    (``position``, m, in ``frame_id``). :meth:`decode` checks these fields as :meth:`RobotState.decode`
    does (types, ranges, finite numbers, size and nesting caps) and the rest of the payload only as JSON:
    a policy answers a state by its position and does not use the joints, so it does not pay for them."""

    t: float
    seq: int
    position: tuple[float, float, float]
    frame_id: str = WORLD_FRAME

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview | str, key: str = "",
               max_bytes: int = MAX_PAYLOAD_BYTES) -> "StatePose":
        """Parse an untrusted ``lfd.RobotState`` payload; raises nothing but :class:`MessageError` (naming ``key``)."""
        w = _decode_wire(_STATE_POSE_DECODER, payload, key or RobotState.SCHEMA_NAME, max_bytes)
        p = w.ee_pose.position
        return cls(w.timestamp.sec + w.timestamp.nsec * 1e-9, w.seq, (p.x, p.y, p.z), w.frame_id)


KEYBOARD_SOURCE = "keyboard"                  # command sources of the teleoperation faces (a person)
FOXGLOVE_TELEOP_SOURCE = "foxglove/teleop"
REPLAY_SOURCE = "replay"                      # collect replay: a person's recorded commands, gaps included
TELEOP_SOURCES = (KEYBOARD_SOURCE, FOXGLOVE_TELEOP_SOURCE, REPLAY_SOURCE)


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
        return cls._from_wire(_convert(d, _CommandWire))

    @classmethod
    def _from_wire(cls, w: _CommandWire) -> "VelocityCommand":
        lin, ang = w.linear, w.angular
        return cls(t=w.timestamp.sec + w.timestamp.nsec * 1e-9, seq=w.seq, linear=[lin.x, lin.y, lin.z],
                   angular=[ang.x, ang.y, ang.z], source=w.source, frame_id=w.frame_id)

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview | str, key: str = "",
               max_bytes: int = MAX_PAYLOAD_BYTES) -> "VelocityCommand":
        return cls._from_wire(_decode_wire(_COMMAND_DECODER, payload, key or cls.SCHEMA_NAME, max_bytes))

    def encode(self) -> bytes:
        lin, ang = _v3(self.linear), _v3(self.angular)
        if not math.isfinite(lin.x + lin.y + lin.z + ang.x + ang.y + ang.z):
            _finite([lin.x, lin.y, lin.z, ang.x, ang.y, ang.z], self.SCHEMA_NAME)
        return _ENCODER.encode(_CommandOut(_time(self.t), int(self.seq), self.source, self.frame_id, lin, ang))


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
        return cls._from_wire(_convert(d, _WrenchWire))

    @classmethod
    def _from_wire(cls, w: _WrenchWire) -> "WrenchStamped":
        f, tq = w.force, w.torque
        return cls(t=w.timestamp.sec + w.timestamp.nsec * 1e-9, force=[f.x, f.y, f.z], torque=[tq.x, tq.y, tq.z],
                   source=w.source, label=w.label, frame_id=w.frame_id)

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview | str, key: str = "",
               max_bytes: int = MAX_PAYLOAD_BYTES) -> "WrenchStamped":
        return cls._from_wire(_decode_wire(_WRENCH_DECODER, payload, key or cls.SCHEMA_NAME, max_bytes))

    def encode(self) -> bytes:
        f, tq = _v3(self.force), _v3(self.torque)
        if not math.isfinite(f.x + f.y + f.z + tq.x + tq.y + tq.z):
            _finite([f.x, f.y, f.z, tq.x, tq.y, tq.z], self.SCHEMA_NAME)
        return _ENCODER.encode(_WrenchOut(_time(self.t), self.frame_id, self.source, self.label, f, tq))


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
            frame_id=string(d.get("frame_id", WORLD_FRAME), "frame_id"),
        )


EPISODE_EVENTS = ("start", "end", "abort", "discard")


@dataclass
class EpisodeEvent(Message):
    """``lfd.EpisodeEvent`` on ``/episodes`` (MCAP) and ``panda/episode`` (zenoh, teleoperation).

    Episode boundaries are explicit, never inferred from gaps. ``abort`` ends an episode that
    must not be used for learning (interrupted recording). ``discard`` is a person's verdict: it
    ends the open episode ``episode`` as discarded, or, after its ``end``, marks that finished episode
    discarded (a recording is append-only: the verdict is one more event, never a rewrite).
    """

    t: float
    episode: int
    event: str
    task: str = ""
    note: str = ""

    SCHEMA_NAME: ClassVar[str] = "lfd.EpisodeEvent"
    SCHEMA: ClassVar[dict] = {
        "title": "lfd.EpisodeEvent",
        "description": "Start, end, abort or discard of a demonstration episode.",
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
        ep = integer(_get(d, "episode", "episode event"), "episode")
        ev = _get(d, "event", "episode event")
        if ev not in EPISODE_EVENTS:
            raise MessageError(f"event must be one of {EPISODE_EVENTS}, got {str(ev)[:40]!r}")
        return cls(t=unstamp(_get(d, "timestamp", "episode event")), episode=ep, event=ev,
                   task=string(d.get("task", ""), "task"), note=string(d.get("note", ""), "note"))


# ---------------------------------------------------------------- what teleoperation tools send
def _vec3_default_zero(d: Any, where: str) -> list[float]:
    """A ``{x, y, z}`` object whose missing components are zero (tools omit zeros); present ones must be
    finite numbers, and nothing else may be in it."""
    if not isinstance(d, dict):
        raise MessageError(f"{where}: expected an object with x, y, z")
    extra = set(d) - {"x", "y", "z"}
    if extra:
        raise MessageError(f"{where}: unexpected field {sorted(extra)[0][:40]!r}")
    return [number(d[k], f"{where}.{k}") if k in d else 0.0 for k in "xyz"]


@dataclass
class Twist(Message):
    """``geometry_msgs/msg/Twist`` as JSON: what Foxglove's Teleop panel publishes on ``/cmd_vel``,
    ``{"linear": {"x", "y", "z"}, "angular": {"x", "y", "z"}}`` (m/s, rad/s). An input only: the face
    that receives it turns it into a :class:`VelocityCommand` (world frame) after bounding it."""

    linear: list[float]
    angular: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])

    SCHEMA_NAME: ClassVar[str] = "geometry_msgs/msg/Twist"
    SCHEMA: ClassVar[dict] = {
        "title": "geometry_msgs/msg/Twist",
        "description": "Commanded end-effector twist (m/s, rad/s), world frame; missing components are zero.",
        "type": "object",
        "properties": {"linear": _vec3_schema("geometry_msgs/msg/Vector3"),
                       "angular": _vec3_schema("geometry_msgs/msg/Vector3")},
    }

    def to_json(self) -> dict:
        return {"linear": vec3(self.linear), "angular": vec3(self.angular)}

    @classmethod
    def from_json(cls, d: Any) -> "Twist":
        if not isinstance(d, dict) or not ({"linear", "angular"} & set(d)):
            raise MessageError("expected an object with linear and/or angular")
        extra = set(d) - {"linear", "angular"}
        if extra:
            raise MessageError(f"unexpected field {sorted(extra)[0][:40]!r}")
        zero = {"x": 0.0, "y": 0.0, "z": 0.0}
        return cls(linear=_vec3_default_zero(d.get("linear", zero), "linear"),
                   angular=_vec3_default_zero(d.get("angular", zero), "angular"))


EPISODE_ACTIONS = ("start", "stop", "discard")


@dataclass
class EpisodeControl(Message):
    """``lfd.EpisodeControl``: a person's request to ``start`` or ``stop`` an episode, or to
    ``discard`` the open one (else the last finished one). Sent from Foxglove's Publish panel (or any
    tool); the recorder answers with :class:`EpisodeEvent` on ``<robot>/episode``."""

    action: str

    SCHEMA_NAME: ClassVar[str] = "lfd.EpisodeControl"
    SCHEMA: ClassVar[dict] = {
        "title": "lfd.EpisodeControl",
        "description": "Start or stop an episode, or discard the open (else the last) one.",
        "type": "object",
        "properties": {"action": {"type": "string", "enum": list(EPISODE_ACTIONS)}},
        "required": ["action"],
    }

    def to_json(self) -> dict:
        return {"action": self.action}

    @classmethod
    def from_json(cls, d: Any) -> "EpisodeControl":
        a = _get(d, "action", "episode control")
        if a not in EPISODE_ACTIONS:
            raise MessageError(f"action must be one of {EPISODE_ACTIONS}, got {str(a)[:40]!r}")
        return cls(action=a)


MAX_PUSH_FORCE = 100.0       # N: a person's shove; the scripted presets peak at 60 N
MAX_PUSH_DURATION = 2.0      # s


@dataclass
class PushRequest(Message):
    """``lfd.PushRequest`` on ``<robot>/cmd/push``: apply a push now (peak ``force`` N, world frame,
    over ``duration`` s, the sin² profile of :mod:`sim.world.pushes`). Bounded when decoded: at most
    ``MAX_PUSH_FORCE`` N and ``MAX_PUSH_DURATION`` s."""

    force: list[float]
    duration: float = 0.3
    label: str = "push"
    source: str = ""

    SCHEMA_NAME: ClassVar[str] = "lfd.PushRequest"
    SCHEMA: ClassVar[dict] = {
        "title": "lfd.PushRequest",
        "description": f"A push to apply now: peak force (N, world, at most {MAX_PUSH_FORCE:g}) over duration "
                       f"(s, at most {MAX_PUSH_DURATION:g}).",
        "type": "object",
        "properties": {"force": _vec3_schema(), "duration": {"type": "number", "exclusiveMinimum": 0,
                                                             "maximum": MAX_PUSH_DURATION},
                       "label": {"type": "string"}, "source": {"type": "string"}},
        "required": ["force"],
    }

    def to_json(self) -> dict:
        return {"force": vec3(self.force), "duration": float(self.duration), "label": self.label,
                "source": self.source}

    @classmethod
    def from_json(cls, d: Any) -> "PushRequest":
        force = _finite_list(_get(d, "force", "push"), "xyz", "force")
        if math.hypot(*force) > MAX_PUSH_FORCE:
            raise MessageError(f"force: more than {MAX_PUSH_FORCE:g} N")
        duration = number(d.get("duration", 0.3), "duration")
        if not 0.0 < duration <= MAX_PUSH_DURATION:
            raise MessageError(f"duration must be in (0, {MAX_PUSH_DURATION:g}] s")
        return cls(force=force, duration=duration, label=string(d.get("label", "push"), "label")[:64],
                   source=string(d.get("source", ""), "source")[:64])


INPUT_MESSAGES: dict[str, type[Message]] = {m.SCHEMA_NAME: m for m in (Twist, EpisodeControl, PushRequest)}


# ---------------------------------------------------------------- what the live view shows (not recorded)
LIVE_SCHEMAS: dict[str, dict] = {
    "std_msgs/msg/String": {
        "title": "std_msgs/msg/String",
        "description": "A text; on /robot_description the robot's URDF (its meshes are package:// URIs the "
                       "live view serves).",
        "type": "object",
        "properties": {"data": {"type": "string"}},
        "required": ["data"],
    },
    "lfd.LiveMetrics": {
        "title": "lfd.LiveMetrics",
        # one type per field: the viewers' JSON-schema parsers (Foxglove's, Lichtblick's) drop a channel
        # whose field has a union such as ["number", "null"]; a number not known is left out instead
        "description": "Plottable numbers of the live view: speed, push force, distance to the target or "
                       "cycle (m; absent without either), V(x) of the served model (absent without one), "
                       "episode being recorded.",
        "type": "object",
        "properties": {
            "timestamp": _time_schema(),
            "speed": {"type": "number"},
            "commanded_speed": {"type": "number"},
            "push_force": {"type": "number"},
            "distance": {"type": "number"},
            "lyapunov": {"type": "number"},
            "recording": {"type": "boolean"},
        },
        "required": ["timestamp", "speed", "push_force"],
    },
    "lfd.PolicyInfo": {
        "title": "lfd.PolicyInfo",
        "description": "The policy node's answer on <robot>/policy/info (serve info): model, limits, live statistics.",
        "type": "object",
        "properties": {},            # open: every viewer parser needs the key (Foxglove 1.x iterates it)
    },
    "lfd.FaceStats": {
        "title": "lfd.FaceStats",
        "description": "What a face (Foxglove, keyboard) received from its clients, refused (by reason) and "
                       "sent on as commands.",
        "type": "object",
        "properties": {
            "timestamp": _time_schema(),
            "received": {"type": "integer", "minimum": 0},
            "dropped": {"type": "object", "properties": {}, "additionalProperties": {"type": "integer", "minimum": 0}},
            "commands": {"type": "integer", "minimum": 0},
            "clients": {"type": "integer", "minimum": 0},
        },
        "required": ["timestamp", "received", "dropped", "commands"],
    },
}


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


# ---------------------------------------------------------------- cameras (sim/faces/camera.py publishes them)
# ``<robot>/camera/<name>/image`` carries foxglove.CompressedImage (JPEG, ``data`` base64 as in Foxglove's
# JSON encoding) and ``<robot>/camera/<name>/calibration`` foxglove.CameraCalibration (an ideal pinhole, no
# distortion), both stamped with the simulation time of the state the image was rendered from, in the
# camera's optical frame ``<name>_camera``. Images are the largest payloads of the system: their cap is
# their own (MAX_IMAGE_BYTES), the JPEG inside is checked to be one before anyone decodes it.
MAX_IMAGE_BYTES = 8 * 1024 * 1024
IMAGE_FORMATS = ("jpeg", "png")

CAMERA_SCHEMAS: dict[str, dict] = {
    "foxglove.CompressedImage": {
        "title": "foxglove.CompressedImage",
        "type": "object",
        "properties": {
            "timestamp": _time_schema(),
            "frame_id": {"type": "string"},
            "data": {"type": "string", "contentEncoding": "base64"},
            "format": {"type": "string"},
        },
        "required": ["timestamp", "frame_id", "data", "format"],
    },
    "foxglove.CameraCalibration": {
        "title": "foxglove.CameraCalibration",
        "type": "object",
        "properties": {
            "timestamp": _time_schema(),
            "frame_id": {"type": "string"},
            "width": {"type": "integer", "minimum": 0},
            "height": {"type": "integer", "minimum": 0},
            "distortion_model": {"type": "string"},
            "D": _number_array(),
            "K": {**_number_array(), "minItems": 9, "maxItems": 9},
            "R": {**_number_array(), "minItems": 9, "maxItems": 9},
            "P": {**_number_array(), "minItems": 12, "maxItems": 12},
        },
        "required": ["timestamp", "frame_id", "width", "height", "distortion_model", "D", "K", "R", "P"],
    },
}


def compressed_image(t: float, frame_id: str, data: bytes, fmt: str = "jpeg") -> bytes:
    """The JSON payload of a ``foxglove.CompressedImage`` (what goes on zenoh and into MCAP)."""
    import base64

    return _ENCODE({"timestamp": stamp(t), "frame_id": frame_id, "data": base64.b64encode(data).decode("ascii"),
                    "format": fmt}).encode()


@dataclass
class CompressedImage:
    """A decoded ``foxglove.CompressedImage``: stamp, frame, format and the image bytes."""

    t: float
    frame_id: str
    format: str
    data: bytes

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview | str, key: str = "foxglove.CompressedImage",
               max_bytes: int = MAX_IMAGE_BYTES) -> "CompressedImage":
        """Untrusted payload -> image; raises nothing but :class:`MessageError` naming ``key``."""
        import base64
        import binascii

        d = parse_json(payload, key, max_bytes)
        try:
            fmt = string(_get(d, "format", "image"), "format")
            if fmt not in IMAGE_FORMATS:
                raise MessageError(f"format must be one of {IMAGE_FORMATS}, got {fmt[:20]!r}")
            try:
                data = base64.b64decode(string(_get(d, "data", "image"), "data"), validate=True)
            except (binascii.Error, ValueError):
                raise MessageError("data is not base64") from None
            magic = {"jpeg": b"\xff\xd8\xff", "png": b"\x89PNG"}[fmt]
            if not data.startswith(magic):
                raise MessageError(f"data is not a {fmt} image")
            return cls(t=unstamp(_get(d, "timestamp", "image")), frame_id=string(_get(d, "frame_id", "image"),
                                                                                    "frame_id")[:128],
                       format=fmt, data=data)
        except MessageError as e:
            raise MessageError(f"{key}: {e}") from None


@dataclass
class CameraCalibration:
    """A decoded ``foxglove.CameraCalibration`` (the fields a recorder and a viewer need)."""

    t: float
    frame_id: str
    width: int
    height: int
    K: list[float]

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview | str, key: str = "foxglove.CameraCalibration",
               max_bytes: int = 16 * 1024) -> "CameraCalibration":
        """Untrusted payload -> calibration; raises nothing but :class:`MessageError` naming ``key``."""
        d = parse_json(payload, key, max_bytes)
        try:
            size = [integer(_get(d, k, "calibration"), k, 1, 1 << 16) for k in ("width", "height")]
            K = _finite_array(_get(d, "K", "calibration"), "K", 9)
            for k, n in (("D", None), ("R", 9), ("P", 12)):
                _finite_array(_get(d, k, "calibration"), k, n)
            string(_get(d, "distortion_model", "calibration"), "distortion_model")
            return cls(t=unstamp(_get(d, "timestamp", "calibration")),
                       frame_id=string(_get(d, "frame_id", "calibration"), "frame_id")[:128],
                       width=size[0], height=size[1], K=K)
        except MessageError as e:
            raise MessageError(f"{key}: {e}") from None


def camera_calibration(t: float, frame_id: str, width: int, height: int, fx: float, fy: float, cx: float,
                       cy: float) -> dict:
    """``foxglove.CameraCalibration`` of an ideal pinhole camera (no distortion, R = I, P = [K | 0])."""
    return {"timestamp": stamp(t), "frame_id": frame_id, "width": int(width), "height": int(height),
            "distortion_model": "plumb_bob", "D": [0.0, 0.0, 0.0, 0.0, 0.0],
            "K": [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0], "R": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            "P": [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]}


def schema_of(name: str) -> dict:
    """The JSON schema registered for a schema name (ours or Foxglove's)."""
    if name in LFD_MESSAGES:
        return LFD_MESSAGES[name].SCHEMA
    if name in FOXGLOVE_SCHEMAS:
        return FOXGLOVE_SCHEMAS[name]
    if name in INPUT_MESSAGES:
        return INPUT_MESSAGES[name].SCHEMA
    if name in LIVE_SCHEMAS:
        return LIVE_SCHEMAS[name]
    if name in CAMERA_SCHEMAS:
        return CAMERA_SCHEMAS[name]
    raise KeyError(f"unknown schema {name!r}")


def ee_pose_from_state(s: RobotState) -> dict:
    """The ``foxglove.PoseInFrame`` a recorder derives from a state (for Foxglove's 3-D panel)."""
    return pose_in_frame(s.t, s.ee_position, s.ee_orientation, s.frame_id)


def joint_states_from_state(s: RobotState) -> dict:
    return joint_states(s.t, s.joint_names, s.q, s.dq, s.tau)
