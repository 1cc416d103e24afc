"""The standard ROS 2 messages this system speaks, in CDR, through a kept library (``rosbags``).

Types, definitions, RIHS01 type hashes and CDR come from rosbags' ROS 2 Jazzy type store (the same
definitions and hashes from Humble-era ``common_interfaces`` through Kilted); nothing here encodes a
byte by hand. The builders turn our values (seconds, metres, PyBullet quaternions x, y, z, w) into
message objects; the readers turn decoded messages back into checked values.

Every CDR payload from outside is untrusted: :func:`decode` caps its size before decoding and raises
nothing but :class:`Ros2MessageError` (a :class:`~sim.bus.messages.MessageError` naming the key and the
problem), whatever rosbags' generated deserialiser trips on; the readers accept only finite numbers of
sane magnitude (:data:`MAX_ABS`) and stamps a ``builtin_interfaces/Time`` can hold.
"""

from __future__ import annotations

import math
import struct
from functools import lru_cache
from typing import Any, Sequence

from rosbags.typesys import Stores, get_typestore

from sim.bus.messages import MAX_PAYLOAD_BYTES, MessageError

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)     # immutable after construction: type classes and codecs
_T = TYPESTORE.types

JOINT_STATE = "sensor_msgs/msg/JointState"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TRANSFORM_STAMPED = "geometry_msgs/msg/TransformStamped"
TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
WRENCH_STAMPED = "geometry_msgs/msg/WrenchStamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
CLOCK = "rosgraph_msgs/msg/Clock"
STRING = "std_msgs/msg/String"
LOG = "rcl_interfaces/msg/Log"

MAX_ABS = 1e9                 # |value| a position, velocity or force field may have (metres, m/s, N)
_INT32 = 2**31


class Ros2MessageError(MessageError):
    """A CDR payload that is not a valid message of the expected ROS 2 type (or holds values out of range)."""


@lru_cache(maxsize=None)
def type_hash(typename: str) -> str:
    """The ``RIHS01_<sha256>`` type hash of a ROS 2 type (what rmw_zenoh puts in keys and tokens)."""
    return TYPESTORE.hash_rihs01(typename)


@lru_cache(maxsize=None)
def msgdef(typename: str) -> str:
    """The ``ros2msg`` definition text of a type and its dependencies (an MCAP schema's data)."""
    return TYPESTORE.generate_msgdef(typename, ros_version=2)[0]


def dds_name(typename: str) -> str:
    """``geometry_msgs/msg/Twist`` -> ``geometry_msgs::msg::dds_::Twist_`` (rmw_zenoh's type name)."""
    pkg, kind, name = typename.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def encode(message: Any, typename: str) -> bytes:
    """A message object -> CDR little endian, with its 4-byte encapsulation header."""
    return bytes(TYPESTORE.serialize_cdr(message, typename))


def decode(payload: bytes | bytearray | memoryview, typename: str, where: str,
           max_bytes: int = MAX_PAYLOAD_BYTES) -> Any:
    """Untrusted CDR -> a message object of ``typename``; raises only :class:`Ros2MessageError`."""
    n = len(payload)
    if n > max_bytes:
        raise Ros2MessageError(f"{where}: payload of {n} bytes exceeds the {max_bytes}-byte cap")
    try:
        return TYPESTORE.deserialize_cdr(bytes(payload), typename)
    except Exception as e:  # rosbags' SerdeError, and whatever its generated code trips on for garbage
        raise Ros2MessageError(f"{where}: not a valid CDR {typename} ({type(e).__name__})") from None


# ---------------------------------------------------------------- builders: our values -> messages
def time_msg(t: float) -> Any:
    """Seconds (>= 0) -> ``builtin_interfaces/Time``."""
    sec = int(t)
    nsec = int(round((t - sec) * 1e9))
    if nsec >= 1_000_000_000:
        sec, nsec = sec + 1, nsec - 1_000_000_000
    return _T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)


def set_time(stamp: Any, t: float) -> None:
    """Refill a ``builtin_interfaces/Time`` in place with ``t`` seconds (as :func:`time_msg` would)."""
    sec = int(t)
    nsec = int(round((t - sec) * 1e9))
    if nsec >= 1_000_000_000:
        sec, nsec = sec + 1, nsec - 1_000_000_000
    stamp.sec, stamp.nanosec = sec, nsec


def set_xyz(v: Any, values: Sequence[float]) -> None:
    """Refill a Vector3 / Point in place (and a Quaternion's x, y, z, w with four values)."""
    v.x, v.y, v.z = float(values[0]), float(values[1]), float(values[2])
    if len(values) == 4:
        v.w = float(values[3])


def header(t: float, frame_id: str, stamp: Any = None) -> Any:
    """A header at ``t`` seconds, or at an exact decoded ``stamp`` (an answer echoes its question's)."""
    return _T["std_msgs/msg/Header"](stamp=time_msg(t) if stamp is None else stamp, frame_id=frame_id)


def _vector3(v: Sequence[float]) -> Any:
    return _T["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _quaternion(q: Sequence[float]) -> Any:
    return _T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))


def joint_state(t: float, names: Sequence[str], q: Sequence[float], dq: Sequence[float],
                tau: Sequence[float], frame_id: str = "") -> Any:
    import numpy as np

    f64 = lambda v: np.asarray(v, dtype=np.float64)  # noqa: E731
    return _T[JOINT_STATE](header=header(t, frame_id), name=list(names), position=f64(q), velocity=f64(dq),
                           effort=f64(tau))


def pose_stamped(t: float, frame_id: str, position: Sequence[float], orientation: Sequence[float]) -> Any:
    p = _T["geometry_msgs/msg/Point"](x=float(position[0]), y=float(position[1]), z=float(position[2]))
    return _T[POSE_STAMPED](header=header(t, frame_id), pose=_T["geometry_msgs/msg/Pose"](
        position=p, orientation=_quaternion(orientation)))


def twist(linear: Sequence[float], angular: Sequence[float]) -> Any:
    return _T[TWIST](linear=_vector3(linear), angular=_vector3(angular))


def twist_stamped(t: float, frame_id: str, linear: Sequence[float], angular: Sequence[float],
                  stamp: Any = None) -> Any:
    return _T[TWIST_STAMPED](header=header(t, frame_id, stamp), twist=twist(linear, angular))


def wrench_stamped(t: float, frame_id: str, force: Sequence[float], torque: Sequence[float]) -> Any:
    return _T[WRENCH_STAMPED](header=header(t, frame_id), wrench=_T["geometry_msgs/msg/Wrench"](
        force=_vector3(force), torque=_vector3(torque)))


def transform_stamped(t: float, parent: str, child: str, translation: Sequence[float],
                      rotation: Sequence[float]) -> Any:
    return _T[TRANSFORM_STAMPED](header=header(t, parent), child_frame_id=child,
                                 transform=_T["geometry_msgs/msg/Transform"](
                                     translation=_vector3(translation), rotation=_quaternion(rotation)))


def tf_message(transforms: Sequence[Any]) -> Any:
    return _T[TF_MESSAGE](transforms=list(transforms))


def clock(t: float) -> Any:
    return _T[CLOCK](clock=time_msg(t))


def string(text: str) -> Any:
    return _T[STRING](data=text)


LOG_LEVELS = {1: 10, 2: 20, 3: 30, 4: 40, 5: 50}    # foxglove.Log level -> rcl_interfaces/Log level


def log(t: float, level: int, name: str, message: str, file: str = "", line: int = 0) -> Any:
    return _T[LOG](stamp=time_msg(t), level=LOG_LEVELS.get(level, 0), name=name, msg=message, file=file,
                   function="", line=int(line))


# ---------------------------------------------------------------- readers: decoded messages -> checked values
def _finite(x: Any, where: str) -> float:
    if isinstance(x, float) and math.isfinite(x) and abs(x) <= MAX_ABS:
        return x
    raise Ros2MessageError(f"{where}: {'non-finite' if isinstance(x, float) else 'non-numeric'} or "
                           f"out-of-range value")


def vec3(v: Any, where: str) -> list[float]:
    """A decoded Vector3 or Point -> [x, y, z], finite and within :data:`MAX_ABS`."""
    return [_finite(v.x, f"{where}.x"), _finite(v.y, f"{where}.y"), _finite(v.z, f"{where}.z")]


def quat(q: Any, where: str) -> list[float]:
    """A decoded Quaternion -> [x, y, z, w] (PyBullet order), finite."""
    return [_finite(q.x, f"{where}.x"), _finite(q.y, f"{where}.y"), _finite(q.z, f"{where}.z"),
            _finite(q.w, f"{where}.w")]


def seconds(stamp: Any, where: str) -> float:
    """A decoded ``builtin_interfaces/Time`` -> seconds; negative times and nanosec >= 1e9 are refused."""
    sec, nsec = stamp.sec, stamp.nanosec
    if not (0 <= sec < _INT32 and 0 <= nsec < 1_000_000_000):
        raise Ros2MessageError(f"{where}: stamp {sec} s {nsec} ns is not a time >= 0")
    return sec + nsec * 1e-9


def stamp_key(stamp: Any) -> tuple[int, int]:
    """The exact (sec, nanosec) of a stamp: what answers are matched by (no float rounding)."""
    return int(stamp.sec), int(stamp.nanosec)


# ---------------------------------------------------------------- fixed layouts: the hot messages, no objects
# The messages a 1 kHz loop sends and reads have a CDR layout that is fixed once their strings (frame ids,
# joint names) are: everything but the stamp and the float64 fields is the same bytes every time. A layout
# is built once (alignment computed here, relative to the body after the 4-byte encapsulation header, as
# CDR wants) and a message is one ``struct.pack``: ~1 µs instead of rosbags' ~14 µs with message objects.
# Reading one is a bounds check and one ``unpack_from``. rosbags stays the reference and the fallback
# (a big-endian payload); the tests check that both agree byte for byte, and on every hostile payload.
ENCAPSULATION = b"\x00\x01\x00\x00"      # CDR, little endian


class _Layout:
    """A message's ``struct`` format, built field by field: constant bytes (zero padding included) gather
    into chunks, which the format holds as ``s`` fields between the value fields."""

    def __init__(self) -> None:
        self.fmt, self.pos, self.chunks, self._pending = ["<4s"], 0, [], bytearray()

    def pad(self, k: int) -> None:
        self._pending += b"\0" * ((-self.pos) % k)
        self.pos += (-self.pos) % k

    def const(self, data: bytes, align: int = 1) -> None:
        self.pad(align)
        self._pending += data
        self.pos += len(data)

    def string(self, text: str) -> None:
        raw = text.encode() + b"\0"
        self.const(struct.pack("<I", len(raw)) + raw, 4)

    def values(self, code: str, size: int, count: int = 1) -> None:
        self.pad(size)
        self._flush()
        self.fmt.append(f"{count}{code}")
        self.pos += size * count

    def _flush(self) -> None:
        if self._pending:
            self.fmt.append(f"{len(self._pending)}s")
            self.chunks.append(bytes(self._pending))
            self._pending = bytearray()

    def struct(self) -> struct.Struct:
        self._flush()
        return struct.Struct("".join(self.fmt))


class StampedCdr:
    """A std_msgs/Header and then ``n`` float64 fields only: PoseStamped (7: position, orientation x y z w),
    TwistStamped and WrenchStamped (6), in frame ``frame_id``."""

    def __init__(self, n: int, frame_id: str):
        lay = _Layout()
        lay.values("i", 4)
        lay.values("I", 4)
        lay.string(frame_id)
        lay.values("d", 8, n)
        self._s = lay.struct()
        (self._frame,) = lay.chunks
        self.size = self._s.size

    def encode(self, sec: int, nsec: int, values) -> bytes:
        return self._s.pack(ENCAPSULATION, sec, nsec, self._frame, *values)


class JointStateCdr:
    """sensor_msgs/JointState with fixed joint ``names`` (and as many positions, velocities, efforts)."""

    def __init__(self, names: list[str], frame_id: str = ""):
        lay = _Layout()
        lay.values("i", 4)
        lay.values("I", 4)
        lay.string(frame_id)
        n = len(names)
        lay.const(struct.pack("<I", n), 4)
        for name in names:
            lay.string(name)
        for _ in range(3):                    # position, velocity, effort: sequence<float64>
            lay.const(struct.pack("<I", n), 4)
            lay.values("d", 8, n)
        self._s = lay.struct()
        self._head, self._mid, self._mid2 = lay.chunks

    def encode(self, sec: int, nsec: int, q, dq, tau) -> bytes:
        return self._s.pack(ENCAPSULATION, sec, nsec, self._head, *q, self._mid, *dq, self._mid2, *tau)


class TransformCdr:
    """tf2_msgs/TFMessage holding one geometry_msgs/TransformStamped ``parent`` -> ``child``."""

    def __init__(self, parent: str, child: str):
        lay = _Layout()
        lay.const(struct.pack("<I", 1))       # sequence of one transform
        lay.values("i", 4)
        lay.values("I", 4)
        lay.string(parent)
        lay.string(child)
        lay.values("d", 8, 7)
        self._s = lay.struct()
        self._count, self._names = lay.chunks

    def encode(self, sec: int, nsec: int, translation, rotation) -> bytes:
        return self._s.pack(ENCAPSULATION, self._count, sec, nsec, self._names, *translation, *rotation)


_CLOCK = struct.Struct("<4siI")


def clock_cdr(sec: int, nsec: int) -> bytes:
    """rosgraph_msgs/Clock."""
    return _CLOCK.pack(ENCAPSULATION, sec, nsec)


def stamp_of(t: float) -> tuple[int, int]:
    """Seconds (>= 0) -> (sec, nanosec), as :func:`time_msg`."""
    sec = int(t)
    nsec = int(round((t - sec) * 1e9))
    if nsec >= 1_000_000_000:
        sec, nsec = sec + 1, nsec - 1_000_000_000
    return sec, nsec


_HEAD = struct.Struct("<iII")


def read_stamped(payload: bytes, n: int, typename: str, where: str,
                 max_bytes: int = MAX_PAYLOAD_BYTES) -> tuple[tuple[int, int], str, tuple[float, ...]]:
    """Untrusted CDR of a Header + ``n`` float64 message (see :class:`StampedCdr`) -> ((sec, nanosec),
    frame_id, values), the values finite and within :data:`MAX_ABS`, the stamp a time >= 0. Raises only
    :class:`Ros2MessageError`. A big-endian payload goes through rosbags."""
    size = len(payload)
    if size > max_bytes:
        raise Ros2MessageError(f"{where}: payload of {size} bytes exceeds the {max_bytes}-byte cap")
    if payload[:4] != ENCAPSULATION:
        return _read_stamped_slow(payload, n, typename, where, max_bytes)
    if size < 16:
        raise Ros2MessageError(f"{where}: not a valid CDR {typename} ({size} bytes)")
    sec, nsec, slen = _HEAD.unpack_from(payload, 4)
    end = 16 + slen
    if slen == 0 or end > size or payload[end - 1] != 0:
        raise Ros2MessageError(f"{where}: not a valid CDR {typename} (header.frame_id)")
    try:
        frame = payload[16:end - 1].decode()
    except UnicodeDecodeError:
        raise Ros2MessageError(f"{where}: header.frame_id is not UTF-8") from None
    off = end + (-(end - 4)) % 8
    need = off + 8 * n
    if not need <= size <= need + 3:           # CDR may pad the end to 4 bytes
        raise Ros2MessageError(f"{where}: not a valid CDR {typename} ({size} bytes, expected {need})")
    values = _doubles(n).unpack_from(payload, off)
    _check(sec, nsec, values, where)
    return (sec, nsec), frame, values


def read_doubles(payload: bytes, n: int, typename: str, where: str,
                 max_bytes: int = MAX_PAYLOAD_BYTES) -> tuple[float, ...]:
    """Untrusted CDR of a message of ``n`` float64 fields only (geometry_msgs/Twist: 6), checked as above."""
    size = len(payload)
    if size > max_bytes:
        raise Ros2MessageError(f"{where}: payload of {size} bytes exceeds the {max_bytes}-byte cap")
    if payload[:4] != ENCAPSULATION:
        msg = decode(payload, typename, where, max_bytes)
        values = _flat_values(msg, typename)
    else:
        need = 4 + 8 * n
        if not need <= size <= need + 3:
            raise Ros2MessageError(f"{where}: not a valid CDR {typename} ({size} bytes, expected {need})")
        values = _doubles(n).unpack_from(payload, 4)
    _check(0, 0, values, where)
    return values


@lru_cache(maxsize=None)
def _doubles(n: int) -> struct.Struct:
    return struct.Struct(f"<{n}d")


def _check(sec: int, nsec: int, values: tuple[float, ...], where: str) -> None:
    if not (0 <= sec < _INT32 and 0 <= nsec < 1_000_000_000):
        raise Ros2MessageError(f"{where}: stamp {sec} s {nsec} ns is not a time >= 0")
    if not (math.isfinite(sum(values)) and max(map(abs, values)) <= MAX_ABS):
        raise Ros2MessageError(f"{where}: a non-finite or out-of-range value")


def _flat_values(msg: Any, typename: str) -> tuple[float, ...]:
    """The float64 fields of a decoded message of a fixed layout, in CDR order."""
    if typename == POSE_STAMPED:
        p, o = msg.pose.position, msg.pose.orientation
        return p.x, p.y, p.z, o.x, o.y, o.z, o.w
    if typename == TWIST_STAMPED:
        msg = msg.twist
    elif typename == WRENCH_STAMPED:
        w = msg.wrench
        return w.force.x, w.force.y, w.force.z, w.torque.x, w.torque.y, w.torque.z
    return msg.linear.x, msg.linear.y, msg.linear.z, msg.angular.x, msg.angular.y, msg.angular.z


def _read_stamped_slow(payload: bytes, n: int, typename: str, where: str,
                       max_bytes: int) -> tuple[tuple[int, int], str, tuple[float, ...]]:
    msg = decode(payload, typename, where, max_bytes)
    values = tuple(float(v) for v in _flat_values(msg, typename))
    if len(values) != n:
        raise Ros2MessageError(f"{where}: not a {typename}")
    stamp = msg.header.stamp
    _check(int(stamp.sec), int(stamp.nanosec), values, where)
    return (int(stamp.sec), int(stamp.nanosec)), msg.header.frame_id, values
