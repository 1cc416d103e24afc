"""ROS 2 bags out and in: ``collect export --format ros2`` and ``learn fit BAG --topic ...``.

**Out** (:func:`export_ros2`): every channel of a recording that has a standard ROS 2 type becomes a
topic of a rosbag2 directory (``metadata.yaml`` + one MCAP file, profile ``ros2``, ``ros2msg`` schemas,
``cdr`` messages), written by ``rosbags``' rosbag2 writer, so ``ros2 bag play DIR`` and Foxglove open it:

    foxglove.JointStates       -> sensor_msgs/msg/JointState
    foxglove.PoseInFrame       -> geometry_msgs/msg/PoseStamped
    lfd.TwistInFrame           -> geometry_msgs/msg/TwistStamped
    lfd.VelocityCommand        -> geometry_msgs/msg/TwistStamped
    lfd.WrenchStamped          -> geometry_msgs/msg/WrenchStamped
    foxglove.FrameTransforms   -> tf2_msgs/msg/TFMessage
    foxglove.Log               -> rcl_interfaces/msg/Log
    lfd.EpisodeEvent           -> std_msgs/msg/String (the event's JSON: episode boundaries survive)

``lfd.RobotState`` has no standard type (its joints, pose and twist are in the topics above) and is
left out, said so in the summary. The run metadata goes to ``metadata.yaml``'s ``custom_data``
(``lfd.run``), so a bag we exported is learned with the recording's own task frame and target.

**In** (:func:`read_bag_demos`): demonstrations from a rosbag2 directory, a ROS 2 ``.mcap`` file, or a
directory of several bags (one demonstration per bag), read with ``rosbags``. The positions come
from one topic: ``geometry_msgs/msg/PoseStamped`` (the pose's position), ``geometry_msgs/msg/
TransformStamped`` (the translation) or ``tf2_msgs/msg/TFMessage`` (a child frame, composed up to its
root through the other transforms of ``/tf`` and ``/tf_static``). Within a bag, demonstrations are cut
by an episodes topic (``std_msgs/msg/String``: ``start`` / ``end`` / ``abort``, or our events' JSON;
default ``/episodes`` when present), else at pauses longer than ``gap`` seconds, else the bag is one.
Times are the header stamps (the bag's receive times when stamps are zero). Task frame and target
are chosen as for our recordings: the ``lfd.run`` metadata's when the bag carries it, otherwise the
pose's own frame, 3-D, target left to ``learn fit`` (the mean of the end points). Every CDR message
passes :func:`sim.bus.ros2.decode` and the range-checked readers; a bad bag is one line naming it.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from collect.export import DemoArrays
from collect.mcap_io import RUN_METADATA, RecordingError, RunMetadata
from collect.reader import scan_file
from sim.bus import ros2
from sim.bus.messages import (
    EE_FRAME,
    EPISODE_EVENTS,
    EpisodeEvent,
    MessageError,
    TwistInFrame,
    VelocityCommand,
    WrenchStamped,
    integer,
    number,
    parse_json,
    string,
    unstamp,
)
from sim.errors import first_line

EXPORTED_TYPES = {
    "foxglove.JointStates": ros2.JOINT_STATE,
    "foxglove.PoseInFrame": ros2.POSE_STAMPED,
    TwistInFrame.SCHEMA_NAME: ros2.TWIST_STAMPED,
    VelocityCommand.SCHEMA_NAME: ros2.TWIST_STAMPED,
    WrenchStamped.SCHEMA_NAME: ros2.WRENCH_STAMPED,
    "foxglove.FrameTransforms": ros2.TF_MESSAGE,
    "foxglove.Log": ros2.LOG,
    EpisodeEvent.SCHEMA_NAME: ros2.STRING,
}
POSITION_TYPES = (ros2.POSE_STAMPED, ros2.TRANSFORM_STAMPED, ros2.TF_MESSAGE)
CUSTOM_RUN = RUN_METADATA                # metadata.yaml custom_data key holding the run metadata (JSON)
MAX_BAG_MESSAGE_BYTES = 16 * 1024 * 1024  # one CDR message read from a bag
MAX_SAMPLES = 2_000_000                  # positions read from one source (learn's own bound)


# ================================================================ out
@dataclass
class Ros2Export:
    out: Path
    topics: dict[str, tuple[str, int]]            # topic -> (ROS 2 type, messages)
    skipped: dict[str, str]                        # topic -> schema without a standard ROS 2 type

    def summary(self) -> str:
        n = sum(c for _, c in self.topics.values())
        lines = [f"{self.out}: rosbag2 (MCAP) with {n} messages on {len(self.topics)} topics"]
        lines += [f"  {t:<28} {typ} ({c})" for t, (typ, c) in sorted(self.topics.items())]
        if self.skipped:
            lines.append("  left out (no standard ROS 2 type): " +
                         ", ".join(f"{t} ({s})" for t, s in sorted(self.skipped.items())))
        return "\n".join(lines)


def export_ros2(path_in: str | Path, out_dir: str | Path) -> Ros2Export:
    """Write the ROS 2 bag of recording ``path_in`` to the new directory ``out_dir``."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    scan = scan_file(path_in)
    where = str(scan.path)
    if not scan.complete:
        raise RecordingError(f"{where}: truncated or corrupt MCAP ({scan.problem}); salvage it first with: "
                             f"collect repair {where} -o FIXED.mcap")
    out = Path(out_dir)
    if out.exists():
        raise RecordingError(f"{out}: exists already; the bag directory is created new")
    if not out.parent.is_dir():
        raise RecordingError(f"{out.parent}: no such directory")
    schema_of = {c.id: (scan.schemas[c.schema_id].name if c.schema_id in scan.schemas else "")
                 for c in scan.channels.values()}
    exported = {cid: EXPORTED_TYPES[s] for cid, s in schema_of.items() if s in EXPORTED_TYPES}
    skipped = {c.topic: schema_of[c.id] for c in scan.channels.values() if c.id not in exported}
    counts: dict[str, list] = {}
    writer = Writer(out, version=9, storage_plugin=StoragePlugin.MCAP)
    try:
        writer.open()
        runs = [m for m in scan.metadata if m.name == RUN_METADATA]
        if runs:
            writer.set_custom_data(CUSTOM_RUN, json.dumps(runs[0].metadata))
        conns = {}
        for cid, typename in exported.items():
            ch = scan.channels[cid]
            key = (ch.topic, typename)
            if key not in conns:
                conns[key] = writer.add_connection(ch.topic, typename, typestore=ros2.TYPESTORE)
                counts[ch.topic] = [typename, 0]
        for m in sorted(scan.messages, key=lambda m: m.log_time):
            if m.channel_id not in exported:
                continue
            ch, typename = scan.channels[m.channel_id], exported[m.channel_id]
            msg = _to_ros(schema_of[m.channel_id], m.data, f"{where}: {ch.topic} at t={m.log_time * 1e-9:.3f}s")
            writer.write(conns[(ch.topic, typename)], m.log_time, ros2.encode(msg, typename))
            counts[ch.topic][1] += 1
    except (OSError, ValueError) as e:   # rosbags' WriterError is an Exception: caught below
        raise RecordingError(first_line(e)) from None
    except Exception as e:
        if isinstance(e, RecordingError):
            raise
        raise RecordingError(f"{out}: cannot write the bag ({first_line(e, 160)})") from None
    finally:
        try:
            writer.close()
        except Exception:
            pass
    return Ros2Export(out, {t: (typ, n) for t, (typ, n) in counts.items()}, skipped)


def _to_ros(schema: str, payload: bytes, where: str) -> Any:
    """One recorded JSON message -> the ROS 2 message of its channel (the recording is untrusted too)."""
    try:
        if schema == TwistInFrame.SCHEMA_NAME:
            m = TwistInFrame.decode(payload, where)
            return ros2.twist_stamped(m.t, m.frame_id, m.linear, m.angular)
        if schema == VelocityCommand.SCHEMA_NAME:
            m = VelocityCommand.decode(payload, where)
            return ros2.twist_stamped(m.t, m.frame_id, m.linear, m.angular)
        if schema == WrenchStamped.SCHEMA_NAME:
            m = WrenchStamped.decode(payload, where)
            return ros2.wrench_stamped(m.t, m.frame_id, m.force, m.torque)
        if schema == EpisodeEvent.SCHEMA_NAME:
            return ros2.string(EpisodeEvent.decode(payload, where).encode().decode())
        d = parse_json(payload, where)
        if schema == "foxglove.JointStates":
            joints = _list(d, "joints")
            return ros2.joint_state(unstamp(_get(d, "timestamp")), [string(_get(j, "name"), "name") for j in joints],
                                    *([number(j.get(k, 0.0), k) for j in joints] for k in ("position", "velocity", "effort")))
        if schema == "foxglove.PoseInFrame":
            pose = _get(d, "pose")
            return ros2.pose_stamped(unstamp(_get(d, "timestamp")), string(_get(d, "frame_id"), "frame_id"),
                                     _xyz(_get(pose, "position"), "xyz"), _xyz(_get(pose, "orientation"), "xyzw"))
        if schema == "foxglove.FrameTransforms":
            return ros2.tf_message([
                ros2.transform_stamped(unstamp(_get(tr, "timestamp")), string(_get(tr, "parent_frame_id"), "parent"),
                                       string(_get(tr, "child_frame_id"), "child"),
                                       _xyz(_get(tr, "translation"), "xyz"), _xyz(_get(tr, "rotation"), "xyzw"))
                for tr in _list(d, "transforms")])
        if schema == "foxglove.Log":
            return ros2.log(unstamp(_get(d, "timestamp")), integer(_get(d, "level"), "level", 0, 6),
                            string(_get(d, "name"), "name"), string(_get(d, "message"), "message"),
                            string(d.get("file", ""), "file"), integer(d.get("line", 0), "line", 0, 2**31))
    except MessageError as e:
        raise RecordingError(str(e) if str(e).startswith(where) else f"{where}: {e}") from None
    except (TypeError, AttributeError, ValueError, IndexError) as e:   # a shape the schema does not allow
        raise RecordingError(f"{where}: malformed {schema} ({type(e).__name__})") from None
    raise AssertionError(schema)


def _get(d: Any, key: str) -> Any:
    if not isinstance(d, dict) or key not in d:
        raise MessageError(f"missing field '{key}'")
    return d[key]


def _list(d: Any, key: str) -> list:
    v = _get(d, key)
    if not isinstance(v, list):
        raise MessageError(f"'{key}' must be an array")
    return v


def _xyz(d: Any, keys: str) -> list[float]:
    if not isinstance(d, dict):
        raise MessageError(f"expected an object with {', '.join(keys)}")
    return [number(_get(d, k), k) for k in keys]


# ================================================================ in
@dataclass(frozen=True)
class BagSelection:
    """What to learn from in a bag (``learn fit BAG --topic ... [--child-frame F] [--episodes-topic T] [--gap S]``)."""

    topic: str | None = None            # default: /<robot>/ee_pose of our export, else the only pose topic
    child_frame: str | None = None      # for a TFMessage topic
    episodes_topic: str | None = None   # default: /episodes when the bag has it
    gap: float = 1.0                    # s; a longer pause starts a new demonstration (0: never)


@dataclass
class _Track:
    """The chosen topic of one bag, decoded: sample times (stamps and receive times) and positions."""

    bag: Path
    stamp: np.ndarray                   # (N,) s, header stamps (or receive times when stamps are 0)
    received: np.ndarray                # (N,) s, the bag's receive times
    x: np.ndarray                       # (N, 3) m
    frame: str                          # frame of the positions
    events: list[tuple[float, str]] = field(default_factory=list)   # (receive time s, start|end|abort)


def is_ros2_mcap(path: str | Path) -> bool:
    """A ``.mcap`` whose header says profile ``ros2`` (a ROS 2 bag file, not one of our recordings); reads
    only the header record."""
    import io
    import struct

    from mcap.data_stream import ReadDataStream
    from mcap.records import Header

    try:
        with open(path, "rb") as f:
            head = f.read(8 + 9)
            if len(head) < 17 or head[:5] != b"\x89MCAP" or head[8] != 0x01:
                return False
            (length,) = struct.unpack("<Q", head[9:17])
            body = f.read(min(length, 1 << 16))
        return Header.read(ReadDataStream(io.BytesIO(body))).profile == "ros2"
    except Exception:   # not an MCAP header: not a ROS 2 bag (the caller's reader says what it is)
        return False


def bag_paths(path: str | Path) -> list[Path]:
    """The bags ``path`` names: itself (a rosbag2 directory or a ``.mcap``), or the bags inside a directory."""
    p = Path(path)
    if not p.exists():
        raise RecordingError(f"{p}: no such file or directory")
    if p.is_file() or (p / "metadata.yaml").is_file():
        return [p]
    inner = sorted(c for c in p.iterdir() if (c.is_dir() and (c / "metadata.yaml").is_file())
                   or (c.is_file() and c.suffix == ".mcap"))
    if not inner:
        raise RecordingError(f"{p}: is a directory, but neither a rosbag2 directory (no metadata.yaml) nor one "
                             f"holding bags (rosbag2 directories or .mcap files)")
    return inner


def read_bag_demos(path: str | Path, selection: BagSelection = BagSelection(),
                   include_aborted: bool = False) -> DemoArrays:
    """Demonstrations from the bag(s) at ``path`` (see the module doc); raises one-line ``RecordingError``."""
    if not (selection.gap >= 0 and math.isfinite(selection.gap)):
        raise RecordingError(f"--gap must be >= 0 seconds, got {selection.gap}")
    bags = bag_paths(path)
    run: RunMetadata | None = None
    usable = ("complete", "aborted") if include_aborted else ("complete",)
    xs, ts, episodes, skipped, frames = [], [], [], {}, set()
    k = 0                                       # demonstrations are numbered over all bags
    for bag in bags:
        track, bag_run = _read_track(bag, selection)
        run = run or bag_run
        frames.add(track.frame)
        for status, mask in _spans(track, selection):
            if status in usable:
                t = track.stamp[mask]
                xs.append(track.x[mask])
                ts.append(t - t[0])
                episodes.append(k)
            else:
                skipped.setdefault(status, []).append(k)
            k += 1
    where = str(path)
    if not xs:
        counts = ", ".join(f"{len(v)} {k}" for k, v in skipped.items())
        raise RecordingError(f"{where}: no demonstration with 2 or more samples ({counts or 'nothing'} found)"
                             + ("; pass --include-aborted to use the aborted ones" if skipped.get("aborted") else ""))
    if len(frames) > 1:
        raise RecordingError(f"{where}: positions in several frames ({', '.join(sorted(frames))}); one at a time")
    frame = frames.pop()
    if run is not None:
        xs = [run.to_task(x) for x in xs]
        meta = {"task": run.task, "kind": run.kind, "frame": {"origin": run.frame_origin, "axes": run.frame_axes},
                "plane": run.plane, "target": run.target, "target_world": run.target_world, "rate": run.rate,
                "seed": run.seed, "software": run.software}
        kind = run.kind
    else:
        meta, kind = {"task": f"ros2 bag {Path(path).name}"}, ""
    meta.update(units="m", source=f"{where} (ROS 2 bag)", episodes=episodes,
                ros2={"topic": selection.topic or (f"/{run.robot}/ee_pose" if run else None), "frame_id": frame,
                      "bags": [str(b) for b in bags]})
    return DemoArrays(x=xs, t=ts, kind=kind, meta=meta, episodes=episodes, source=where, skipped=skipped)


def _read_track(bag: Path, sel: BagSelection) -> tuple[_Track, RunMetadata | None]:
    from rosbags.rosbag2 import Reader

    where = str(bag)
    try:
        with Reader(bag) as reader:
            run = _run_of(reader, where)
            types = {c.topic: c.msgtype for c in reader.connections}
            topic = _choose_topic(types, sel, run, where)
            typename = types[topic]
            episodes_topic = sel.episodes_topic or ("/episodes" if "/episodes" in types else None)
            if episodes_topic is not None and types.get(episodes_topic, ros2.STRING) != ros2.STRING:
                raise RecordingError(f"{where}: episodes topic {episodes_topic} is {types[episodes_topic]}, "
                                     f"expected {ros2.STRING}")
            wanted = {topic}
            if typename == ros2.TF_MESSAGE:
                wanted |= {t for t in ("/tf", "/tf_static") if types.get(t) == ros2.TF_MESSAGE}
            if episodes_topic in types:
                wanted.add(episodes_topic)
            conns = [c for c in reader.connections if c.topic in wanted]
            track = _decode_track(bag, reader.messages(connections=conns), topic, typename, episodes_topic,
                                  sel.child_frame or (EE_FRAME if run is not None else None))
    except RecordingError:
        raise
    except Exception as e:  # rosbags' ReaderError, yaml, sqlite, mcap, zstd and OS errors: a bad bag
        raise RecordingError(f"{where}: not a readable ROS 2 bag ({first_line(e, 160)})") from None
    return track, run


def _run_of(reader: Any, where: str) -> RunMetadata | None:
    custom = getattr(getattr(reader.storage, "metadata", None), "custom", None) or {}
    text = custom.get(CUSTOM_RUN) if isinstance(custom, dict) else None
    if text is None:
        return None
    try:
        record = json.loads(text)
        if not isinstance(record, dict) or not all(isinstance(v, str) for v in record.values()):
            raise ValueError("not an object of strings")
    except ValueError as e:
        raise RecordingError(f"{where}: custom_data {CUSTOM_RUN} is malformed ({e})") from None
    return RunMetadata.from_record(record, where)


def _choose_topic(types: dict[str, str], sel: BagSelection, run: RunMetadata | None, where: str) -> str:
    candidates = sorted(t for t, typ in types.items() if typ in POSITION_TYPES)
    listing = ", ".join(f"{t} ({types[t].split('/')[-1]})" for t in candidates) or "none"
    if sel.topic is not None:
        if sel.topic not in types:
            raise RecordingError(f"{where}: no topic {sel.topic} (topics with positions: {listing})")
        if types[sel.topic] not in POSITION_TYPES:
            raise RecordingError(f"{where}: {sel.topic} is {types[sel.topic]}; positions come from "
                                 f"{', '.join(POSITION_TYPES)}")
        return sel.topic
    if run is not None and types.get(f"/{run.robot}/ee_pose") == ros2.POSE_STAMPED:
        return f"/{run.robot}/ee_pose"
    poses = [t for t in candidates if types[t] == ros2.POSE_STAMPED]
    if len(poses) == 1:
        return poses[0]
    raise RecordingError(f"{where}: which topic? pass --topic (topics with positions: {listing})")


def _decode_track(bag: Path, messages: Iterator, topic: str, typename: str, episodes_topic: str | None,
                  child: str | None) -> _Track:
    where = str(bag)
    stamps, received, xs, frames, events = [], [], [], set(), []
    tree: dict[str, tuple[str, np.ndarray, np.ndarray]] = {}    # child -> (parent, translation, rotation)
    for conn, log_ns, raw in messages:
        at = f"{where}: {conn.topic} at {log_ns * 1e-9:.3f}s"
        try:
            msg = ros2.decode(raw, conn.msgtype, at, MAX_BAG_MESSAGE_BYTES)
            if conn.topic == episodes_topic and conn.topic != topic:
                events.append((log_ns * 1e-9, _event_of(msg.data)))
                continue
            if typename == ros2.POSE_STAMPED:
                samples = [(msg.header, ros2.vec3(msg.pose.position, "pose.position"))]
            elif typename == ros2.TRANSFORM_STAMPED:
                samples = [(msg.header, ros2.vec3(msg.transform.translation, "translation"))]
            else:
                samples = _tf_samples(msg, tree, child, conn.topic == topic)
        except MessageError as e:
            raise RecordingError(str(e) if str(e).startswith(at) else f"{at}: {e}") from None
        for hdr, p in samples:
            try:
                stamps.append(ros2.seconds(hdr.stamp, "header.stamp"))
            except MessageError as e:
                raise RecordingError(f"{at}: {e}") from None
            received.append(log_ns * 1e-9)
            xs.append(p)
            frames.add(hdr.frame_id)
        if len(xs) > MAX_SAMPLES:
            raise RecordingError(f"{where}: more than {MAX_SAMPLES} samples on {topic}; cut the bag first")
    if not xs:
        what = f"child frame {child!r} of {topic}" if typename == ros2.TF_MESSAGE else topic
        raise RecordingError(f"{where}: no samples of {what}")
    if len(frames) > 1:
        raise RecordingError(f"{where}: {topic} has positions in several frames ({', '.join(sorted(frames))})")
    stamp, rec = np.asarray(stamps), np.asarray(received)
    if not np.any(stamp > 0):
        stamp = rec.copy()                       # unstamped: the bag's receive times
    order = np.argsort(stamp, kind="stable")
    stamp, rec, x = stamp[order], rec[order], np.asarray(xs, dtype=np.float64)[order]
    keep = np.concatenate([[True], np.diff(stamp) > 0])      # one sample per instant
    return _Track(bag, stamp[keep], rec[keep], x[keep], frames.pop(), events)


def _tf_samples(msg: Any, tree: dict, child: str | None, chosen: bool) -> list[tuple[Any, list[float]]]:
    """Update the transform tree with ``msg``; if, on the chosen topic, it moves ``child`` or one of its
    ancestors, the child's position in the root frame of its chain (stamped as that transform)."""
    stamp = None
    for tr in msg.transforms:
        c = tr.child_frame_id
        if child is None:
            raise MessageError(f"which frame? pass --child-frame (this message moves {c!r})")
        tree[c] = (tr.header.frame_id, np.asarray(ros2.vec3(tr.transform.translation, "translation")),
                   np.asarray(ros2.quat(tr.transform.rotation, "rotation")))
        if stamp is None and (c == child or _is_ancestor(tree, c, child)):
            stamp = tr.header.stamp
    if not chosen or stamp is None or child not in tree:
        return []
    root, p = _compose(tree, child)
    return [(_Header(stamp, root), p.tolist())]


@dataclass
class _Header:
    stamp: Any
    frame_id: str


def _is_ancestor(tree: dict, frame: str, child: str) -> bool:
    seen = 0
    f = child
    while f in tree and seen < 64:
        f = tree[f][0]
        if f == frame:
            return True
        seen += 1
    return False


def _compose(tree: dict, child: str) -> tuple[str, np.ndarray]:
    """``child``'s position in the root of its chain (at most 64 links; a cycle is an error)."""
    p = np.zeros(3)
    f = child
    for _ in range(64):
        if f not in tree:
            return f, p
        parent, t, q = tree[f]
        p = t + _rotate(q, p)
        f = parent
    raise MessageError(f"the transforms above {child!r} form a cycle or a chain of more than 64 links")


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate ``v`` by the quaternion ``q`` (x, y, z, w; normalised here)."""
    n = float(np.linalg.norm(q))
    if not n > 0:
        raise MessageError("a rotation quaternion of norm 0")
    x, y, z, w = q / n
    u = np.array([x, y, z])
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


def _event_of(text: str) -> str:
    """``start`` / ``end`` / ``abort`` (a word, optionally followed by text) or our EpisodeEvent JSON."""
    word = text.strip().split(maxsplit=1)[0].lower() if text.strip() else ""
    if word in EPISODE_EVENTS:
        return word
    try:
        return EpisodeEvent.decode(text.encode(), "episode event").event
    except MessageError:
        raise MessageError(f"episode marker {text[:40]!r} is neither start/end/abort nor an lfd.EpisodeEvent") from None


def _spans(track: _Track, sel: BagSelection) -> list[tuple[str, np.ndarray]]:
    """(status, sample mask) of each demonstration of a bag: by its episode markers, else by pauses."""
    n = len(track.stamp)
    if track.events:
        spans, start = [], None
        for t, ev in sorted(track.events):
            if ev == "start":
                if start is not None:
                    spans.append(("incomplete", (track.received >= start) & (track.received < t)))
                start = t
            elif start is not None:
                spans.append(("complete" if ev == "end" else "aborted",
                              (track.received >= start) & (track.received <= t)))
                start = None
        if start is not None:
            spans.append(("incomplete", track.received >= start))
    else:
        cuts = np.flatnonzero(np.diff(track.stamp) > sel.gap) + 1 if sel.gap > 0 else np.zeros(0, dtype=int)
        edges = [0, *cuts.tolist(), n]
        spans = []
        for a, b in zip(edges[:-1], edges[1:]):
            mask = np.zeros(n, dtype=bool)
            mask[a:b] = True
            spans.append(("complete", mask))
    return [(status if mask.sum() >= 2 or status != "complete" else "short", mask) for status, mask in spans]
