"""rmw_zenoh's wire layout, so that ROS 2 tools running ``RMW_IMPLEMENTATION=rmw_zenoh_cpp`` see and
drive our nodes with no bridge: data keys, graph liveliness tokens, the per-sample attachment.

Facts, from ros2/rmw_zenoh (``docs/design.md``; ``rmw_zenoh_cpp/src/detail/liveliness_utils.cpp``,
``attachment_helpers.cpp``, ``qos.cpp``, ``rmw_publisher_data.cpp``, ``rmw_subscription_data.cpp``,
``rmw_context_impl_s.cpp``) and ``../shared/INTEROP.md``:

- data key ``<domain>/<topic without its leading and trailing '/'>/<pkg>::msg::dds_::<Name>_/<RIHS01 hash>``;
  payload CDR little endian with its 4-byte header; no zenoh encoding is set;
- tokens ``@ros2_lv/<domain>/<zid>/<nid>/<id>/<NN|MP|MS>/<enclave>/<namespace>/<node>[/<topic>/<type>/<hash>/<qos>]``,
  every ``/`` inside a field written ``%`` (the default enclave and the root namespace ``/`` become ``%``);
  ``nid`` and ``id`` count from 0, one counter per context (a node takes its own id twice);
- ``<qos>`` omits every value equal to rmw_zenoh's defaults (reliable, volatile, keep last 42, infinite
  durations, automatic liveliness): rclcpp's default depth 10 reads ``::,10:,:,:,,``;
- an entity's GID is XXH3-128 of its token key, low 64 bits then high 64 bits, each little endian;
- every sample carries a 33-byte attachment written by zenoh-ext's serializer: int64 sequence number
  (from 1), int64 source timestamp (ns, system clock), then the 16-byte GID as a sequence (LEB128
  length 0x10); a subscriber drops a sample without one.

Where ``zenoh-ros2-sdk`` 0.1.8 (the independent peer the tests use) differs, we follow rmw_zenoh: the SDK
numbers samples from 0 (rmw_zenoh from 1), draws random GIDs (rmw_zenoh hashes the token), sets the zenoh
encoding ``application/cdr`` (rmw_zenoh none), accepts samples without an attachment (rmw_zenoh drops
them), and gives every publisher and subscriber a node token of its own from a node counter separate
from the entity counter (rmw_zenoh: one node token, one counter). None of these stops the two talking.

The attachment is packed in zenoh-ext's serializer layout with ``struct`` (one call per sample; the tests
check it against ``zenoh.ext``), the GID hashed by ``xxhash``, CDR and type hashes come from
:mod:`sim.bus.ros2` (rosbags, and its fixed layouts for the hot messages). :class:`RosNode` is one ROS 2
node on an open zenoh session; its publishers and subscribers are plain zenoh ones on the keys above.
"""

from __future__ import annotations

import os
import struct
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

import xxhash
import zenoh

from sim.bus import ros2
from sim.bus.messages import MessageError

ADMIN_SPACE = "@ros2_lv"
NODE, PUBLISHER, SUBSCRIPTION = "NN", "MP", "MS"
GID_BYTES = 16
ATTACHMENT_BYTES = 8 + 8 + 1 + GID_BYTES
DEFAULT_ENCLAVE = "/"
MAX_DOMAIN = 232              # ROS_DOMAIN_ID range ROS 2 documents (0..232)

# rmw's QoS enum values (rmw/types.h) and rmw_zenoh's defaults (qos.cpp)
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2
_RMW_DEFAULT = (RELIABLE, VOLATILE, KEEP_LAST, 42)


class AttachmentError(MessageError):
    """A sample whose attachment is missing or not rmw_zenoh's 33-byte layout."""

    reason = "attachment"


class Ros2SetupError(ValueError):
    """A ROS 2 name or domain that rmw_zenoh cannot carry; the message says which and why."""


@dataclass(frozen=True)
class Qos:
    """The QoS a publisher or subscription declares in its token (durations: infinite, liveliness: automatic)."""

    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = 10                 # rclcpp's default profile

    def key(self) -> str:
        """rmw_zenoh's ``qos_to_keyexpr``: a value equal to its default is left out."""
        d_rel, d_dur, d_hist, d_depth = _RMW_DEFAULT
        rel = "" if self.reliability == d_rel else str(self.reliability)
        dur = "" if self.durability == d_dur else str(self.durability)
        hist = "" if self.history == d_hist else str(self.history)
        depth = "" if self.depth == d_depth else str(self.depth)
        return f"{rel}:{dur}:{hist},{depth}:,:,:,,"


def domain_id(value: int | str | None) -> int:
    """``--ros-domain`` if given, else ``ROS_DOMAIN_ID``, else 0; refused outside 0..232."""
    source = "--ros-domain"
    if value is None:
        value, source = os.environ.get("ROS_DOMAIN_ID", "0") or "0", "ROS_DOMAIN_ID"
    try:
        d = int(value)
    except ValueError:
        raise Ros2SetupError(f"{source}: expected an integer 0..{MAX_DOMAIN}, got {value!r}") from None
    if not 0 <= d <= MAX_DOMAIN:
        raise Ros2SetupError(f"{source}: expected an integer 0..{MAX_DOMAIN}, got {d}")
    return d


# rmw's limits (rmw/validate_full_topic_name.h, validate_node_name.h, validate_namespace.h)
MAX_TOPIC_LENGTH = 255 - 8          # RMW_TOPIC_MAX_NAME_LENGTH: 8 reserved for prefixes
MAX_NODE_NAME_LENGTH = 255          # RMW_NODE_NAME_MAX_NAME_LENGTH
MAX_NAMESPACE_LENGTH = MAX_TOPIC_LENGTH - 2     # RMW_NAMESPACE_MAX_LENGTH
_NAME_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_")   # ASCII, no locale


def _shown(name: str) -> str:
    return repr(name) if len(name) <= 60 else f"{name[:40]!r}... ({len(name)} characters)"


def _topic_problem(name: str, what: str, max_length: int) -> str | None:
    """What rmw's ``rmw_validate_full_topic_name`` refuses in ``name`` (None: valid), in its order of checks."""
    if not name:
        return f"{what} must not be empty"
    if name[0] != "/":
        return f"{what} must be absolute (lead with '/')"
    if name[-1] == "/":
        return f"{what} must not end with '/'"
    for i, c in enumerate(name):
        if c not in _NAME_CHARS and c != "/":
            return f"{what} must contain only ASCII letters, digits, '_' and '/' ({c!r} at {i})"
    for i in range(len(name) - 1):
        if name[i] == "/" and name[i + 1] == "/":
            return f"{what} must not contain repeated '/' (at {i + 1})"
        if name[i] == "/" and name[i + 1].isdigit():
            return f"{what} must not have a token that starts with a digit (at {i + 1})"
    if len(name) > max_length:
        return f"{what} must be at most {max_length} characters, not {len(name)}"
    return None


def check_topic(name: str) -> str:
    """A fully qualified ROS 2 topic name (``/a/b``) as rmw validates it (``rmw_validate_full_topic_name``:
    ASCII letters, digits, ``_``, ``/``; absolute; no empty token, none starting with a digit; at most 247
    characters) — a name no ROS node could match is refused, with a one-line :class:`Ros2SetupError`."""
    problem = _topic_problem(name, "a ROS 2 topic name", MAX_TOPIC_LENGTH)
    if problem is not None:
        raise Ros2SetupError(f"{_shown(name)}: {problem} (e.g. /panda/ee_pose)")
    return name


def check_namespace(name: str) -> str:
    """A node namespace as rmw validates it: ``/``, or a topic-like absolute name of at most 245 characters."""
    if name != "/":
        problem = _topic_problem(name, "a ROS 2 namespace", MAX_NAMESPACE_LENGTH)
        if problem is not None:
            raise Ros2SetupError(f"{_shown(name)}: {problem} (e.g. / or /lab)")
    return name


def check_node_name(name: str) -> str:
    """A ROS 2 node name as rmw validates it (``rmw_validate_node_name``: ASCII letters, digits, ``_``; not
    starting with a digit; at most 255 characters)."""
    if not name:
        problem = "must not be empty"
    elif any(c not in _NAME_CHARS for c in name):
        bad = next(i for i, c in enumerate(name) if c not in _NAME_CHARS)
        problem = f"must contain only ASCII letters, digits and '_' ({name[bad]!r} at {bad})"
    elif name[0].isdigit():
        problem = "must not start with a digit"
    elif len(name) > MAX_NODE_NAME_LENGTH:
        problem = f"must be at most {MAX_NODE_NAME_LENGTH} characters, not {len(name)}"
    else:
        return name
    raise Ros2SetupError(f"{_shown(name)}: a ROS 2 node name {problem} (e.g. panda_sim)")


def mangle(name: str) -> str:
    return name.replace("/", "%")


def data_key(domain: int, topic: str, typename: str) -> str:
    return f"{domain}/{topic.strip('/')}/{ros2.dds_name(typename)}/{ros2.type_hash(typename)}"


def node_token(domain: int, zid: str, nid: int, namespace: str, node: str, enclave: str = DEFAULT_ENCLAVE) -> str:
    return f"{ADMIN_SPACE}/{domain}/{zid}/{nid}/{nid}/{NODE}/{mangle(enclave)}/{mangle(namespace)}/{mangle(node)}"


def endpoint_token(domain: int, zid: str, nid: int, eid: int, kind: str, namespace: str, node: str, topic: str,
                   typename: str, qos: Qos, enclave: str = DEFAULT_ENCLAVE) -> str:
    return (f"{ADMIN_SPACE}/{domain}/{zid}/{nid}/{eid}/{kind}/{mangle(enclave)}/{mangle(namespace)}/{mangle(node)}/"
            f"{mangle(topic)}/{ros2.dds_name(typename)}/{ros2.type_hash(typename)}/{qos.key()}")


def gid_of(token: str) -> bytes:
    """rmw_zenoh's GID of an entity: XXH3-128 of its token key, low then high 64 bits, little endian."""
    return xxhash.xxh3_128_intdigest(token.encode()).to_bytes(GID_BYTES, "little")


_ATTACHMENT = struct.Struct("<qqB16s")     # what zenoh-ext writes for (Int64, Int64, 16 bytes): LEB128 length 16


def encode_attachment(sequence: int, timestamp_ns: int, gid: bytes) -> bytes:
    """The 33 bytes zenoh-ext's serializer writes for ``(Int64(sequence), Int64(timestamp_ns), gid)`` (the
    tests check it against ``zenoh.ext.z_serialize``), packed without it: one struct call per sample."""
    return _ATTACHMENT.pack(sequence, timestamp_ns, GID_BYTES, gid)


@dataclass(frozen=True)
class Attachment:
    sequence: int
    timestamp_ns: int
    gid: bytes


def decode_attachment(raw: bytes | None, where: str) -> Attachment:
    """Check and read an untrusted attachment; raises only :class:`AttachmentError`."""
    if raw is None:
        raise AttachmentError(f"{where}: a sample without the rmw_zenoh attachment")
    if len(raw) != ATTACHMENT_BYTES:
        raise AttachmentError(f"{where}: attachment of {len(raw)} bytes, rmw_zenoh's has {ATTACHMENT_BYTES}")
    seq, stamp, n, gid = _ATTACHMENT.unpack(raw)
    if n != GID_BYTES:        # zenoh-ext's length prefix of the gid bytes (LEB128 16: one byte)
        raise AttachmentError(f"{where}: attachment gid of {n} bytes, expected {GID_BYTES}")
    return Attachment(seq, stamp, gid)


def attachment_of(sample: zenoh.Sample) -> bytes | None:
    a = sample.attachment
    return None if a is None else a.to_bytes()


# ---------------------------------------------------------------- a node on a session
class RosPublisher:
    """A ROS 2 publisher: its token, its zenoh publisher on the data key, its sequence numbers."""

    def __init__(self, session: zenoh.Session, key: str, token_key: str, typename: str):
        self.key, self.token_key, self.typename = key, token_key, typename
        self.gid = gid_of(token_key)
        self._pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP,
                                              reliability=zenoh.Reliability.RELIABLE)
        self._token = session.liveliness().declare_token(token_key)
        self._sequence = 1                  # rmw_zenoh's first sample carries 1
        self._lock = threading.Lock()       # one sequence number per sample, whichever thread puts

    def put(self, message: Any) -> None:
        self.put_cdr(ros2.encode(message, self.typename))

    def put_cdr(self, payload: bytes) -> None:
        with self._lock:
            seq, self._sequence = self._sequence, self._sequence + 1
        self._pub.put(payload, attachment=encode_attachment(seq, time.time_ns(), self.gid))

    @property
    def matched(self) -> bool:
        return bool(self._pub.matching_status.matching)

    def undeclare(self) -> None:
        for d in (self._token, self._pub):
            try:
                d.undeclare()
            except Exception:   # already gone with the session
                pass


class RosSubscription:
    """A ROS 2 subscription: its token and a zenoh subscriber handing samples to ``callback``."""

    def __init__(self, session: zenoh.Session, key: str, token_key: str, typename: str,
                 callback: Callable[[zenoh.Sample], None]):
        self.key, self.token_key, self.typename = key, token_key, typename
        self._sub = session.declare_subscriber(key, callback)
        self._token = session.liveliness().declare_token(token_key)

    def undeclare(self) -> None:
        for d in (self._token, self._sub):
            try:
                d.undeclare()
            except Exception:
                pass


class RosNode:
    """One ROS 2 node (``/namespace/name``) on an open zenoh session, as rmw_zenoh declares one.

    Entity ids count from 0 per node object (rmw_zenoh counts per context; each of our processes holds
    one node, so the two agree). ``close`` undeclares every entity and the node's token.
    """

    def __init__(self, session: zenoh.Session, name: str, namespace: str = "/", domain: int = 0):
        self.session, self.name, self.namespace, self.domain = session, check_node_name(name), namespace, domain
        check_namespace(namespace)
        self.zid = str(session.info.zid())
        self._ids = 0
        self.nid = self._next_id()
        self.token_key = node_token(domain, self.zid, self.nid, namespace, name)
        self._token = session.liveliness().declare_token(self.token_key)
        self._entities: list[RosPublisher | RosSubscription] = []

    @property
    def fully_qualified_name(self) -> str:
        return f"{self.namespace.rstrip('/')}/{self.name}"

    def _next_id(self) -> int:
        i, self._ids = self._ids, self._ids + 1
        return i

    def publisher(self, topic: str, typename: str, qos: Qos = Qos()) -> RosPublisher:
        check_topic(topic)
        token = endpoint_token(self.domain, self.zid, self.nid, self._next_id(), PUBLISHER, self.namespace,
                               self.name, topic, typename, qos)
        pub = RosPublisher(self.session, data_key(self.domain, topic, typename), token, typename)
        self._entities.append(pub)
        return pub

    def subscription(self, topic: str, typename: str, callback: Callable[[zenoh.Sample], None],
                     qos: Qos = Qos()) -> RosSubscription:
        check_topic(topic)
        token = endpoint_token(self.domain, self.zid, self.nid, self._next_id(), SUBSCRIPTION, self.namespace,
                               self.name, topic, typename, qos)
        sub = RosSubscription(self.session, data_key(self.domain, topic, typename), token, typename, callback)
        self._entities.append(sub)
        return sub

    def close(self) -> None:
        for e in reversed(self._entities):
            e.undeclare()
        self._entities.clear()
        try:
            self._token.undeclare()
        except Exception:
            pass


def take(sample: zenoh.Sample, typename: str, where: str, max_bytes: int) -> tuple[Any, Attachment]:
    """An untrusted sample on a ROS 2 data key -> (message, attachment); raises only ``MessageError``
    (:class:`AttachmentError` or :class:`~sim.bus.ros2.Ros2MessageError`)."""
    att = decode_attachment(attachment_of(sample), where)
    return ros2.decode(sample.payload.to_bytes(), typename, where, max_bytes), att
