"""Reading recordings back: ``read_recording(path) -> Recording``, robust to bad files.

Every file is read by one sequential scan (:func:`scan_file`, the non-seeking way): record by record,
checking each record's length against the file size before parsing it and each chunk's CRC after
decompressing it. A complete file ends with a footer; a truncated one stops at the first broken
record — everything before it is intact (``collect repair`` rewrites it). The seeking reader is not
used because it needs the summary at the end of the file, which is exactly what a crash loses.

:func:`read_recording` accepts only complete recordings of ours and raises :class:`RecordingError`
(one line naming the file and the problem) for an empty file, a non-MCAP file, a truncated file, a
valid MCAP that is not ours (no ``lfd.run`` metadata or no ``/panda/state`` channel), or malformed
messages. Episodes come from explicit ``/episodes`` start/end/abort events, never from gaps.
"""

from __future__ import annotations

import io
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Header,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import breakup_chunk

from collect.mcap_io import (
    EPISODE_METADATA,
    MESSAGE_ENCODING,
    RUN_METADATA,
    EpisodeMetadata,
    RecordingError,
    RunMetadata,
)
from sim.bus.messages import (
    EPISODES_TOPIC,
    EpisodeEvent,
    Keys,
    MessageError,
    RobotState,
    WrenchStamped,
    topic,
)

__all__ = ["RecordingError", "Recording", "Episode", "Wrenches", "TopicStats", "Scan",
           "scan_file", "read_recording"]

MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEADER = 9     # opcode (1) + length (8)
_PARSERS = {Opcode.HEADER: Header, Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel,
            Opcode.CHUNK: Chunk, Opcode.METADATA: Metadata, Opcode.DATA_END: DataEnd,
            Opcode.FOOTER: Footer}


# ---------------------------------------------------------------- the scan
@dataclass
class Scan:
    """What a sequential pass over an MCAP file found, up to the first broken record."""

    path: Path
    size: int
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    header: Header | None = None
    complete: bool = False          # footer and closing magic found
    good_bytes: int = 0             # end of the last intact record
    problem: str = ""               # why the scan stopped early ("" when complete)

    def topic_of(self, m: Message) -> str:
        return self.channels[m.channel_id].topic

    @property
    def last_time(self) -> float | None:
        return max(m.log_time for m in self.messages) * 1e-9 if self.messages else None


def scan_file(path: str | Path, drop_data: Callable[[str], bool] | None = None) -> Scan:
    """Scan ``path``; raises :class:`RecordingError` only when it is not an MCAP file at all.

    ``drop_data(topic)``: messages of those topics keep their times but not their payload (camera
    images: a reader that needs them reads them from the file, episode by episode)."""
    path = Path(path)
    try:
        f = open(path, "rb")
    except OSError as e:
        raise RecordingError(f"{path}: cannot open ({e.strerror})") from None
    with f:
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            raise RecordingError(f"{path}: empty file (0 bytes), not an MCAP recording")
        magic = f.read(len(MAGIC))
        if magic != MAGIC[: len(magic)] or not magic:
            raise RecordingError(f"{path}: not an MCAP file (bad magic bytes)")
        scan = Scan(path=path, size=size, good_bytes=len(magic))
        if len(magic) < len(MAGIC):
            scan.problem = f"file ends inside the magic bytes ({size} bytes)"
            return scan
        pending: dict[int, Schema] = {}
        while True:
            offset = f.tell()
            head = f.read(_RECORD_HEADER)
            if len(head) < _RECORD_HEADER:
                scan.problem = f"file ends at byte {size} without a footer"
                return scan
            opcode, length = struct.unpack("<BQ", head)
            if offset + _RECORD_HEADER + length > size:
                name = Opcode(opcode).name if opcode in Opcode._value2member_map_ else f"opcode {opcode}"
                scan.problem = f"{name.lower()} record at byte {offset} is cut off"
                return scan
            body = f.read(length)
            try:
                records = _parse(opcode, body)
            except Exception as e:  # struct.error, McapError, zstd/lz4 errors, UnicodeDecodeError, ...
                scan.problem = f"corrupt record at byte {offset} ({e.__class__.__name__})"
                return scan
            for r in records:
                if isinstance(r, Header):
                    scan.header = r
                elif isinstance(r, Schema):
                    pending[r.id] = r
                    scan.schemas[r.id] = r
                elif isinstance(r, Channel):
                    scan.channels[r.id] = r
                elif isinstance(r, Message):
                    if r.channel_id not in scan.channels:
                        scan.problem = f"message at byte {offset} on unknown channel {r.channel_id}"
                        return scan
                    if drop_data is not None and drop_data(scan.channels[r.channel_id].topic):
                        r = Message(channel_id=r.channel_id, log_time=r.log_time, data=b"",
                                    publish_time=r.publish_time, sequence=r.sequence)
                    scan.messages.append(r)
                elif isinstance(r, Metadata):
                    scan.metadata.append(r)
            scan.good_bytes = offset + _RECORD_HEADER + length
            if opcode == Opcode.FOOTER:
                if f.read(len(MAGIC)) != MAGIC:
                    scan.problem = "footer is not followed by the closing magic bytes"
                    return scan
                scan.complete = True
                scan.good_bytes = f.tell()
                return scan


def _parse(opcode: int, body: bytes) -> list:
    """The records in one outer record (a chunk holds many); raises on any inconsistency."""
    stream = ReadDataStream(io.BytesIO(body))
    if opcode == Opcode.MESSAGE:
        return [Message.read(stream, len(body))]
    cls = _PARSERS.get(opcode)
    if cls is None:  # indexes, statistics, summary offsets, attachments: not needed to read back
        return []
    record = cls.read(stream)
    if isinstance(record, Chunk):
        return breakup_chunk(record, validate_crc=True)
    return [record]


# ---------------------------------------------------------------- the recording
@dataclass
class Wrenches:
    """External wrenches at the end effector (teacher's hand and pushes), world frame."""

    t: np.ndarray           # (W,)
    force: np.ndarray       # (W, 3) N
    torque: np.ndarray      # (W, 3) N·m
    source: list[str]       # "teacher" | "push" | a tool's name
    label: list[str]

    def select(self, mask: np.ndarray) -> "Wrenches":
        idx = np.flatnonzero(mask)
        return Wrenches(self.t[idx], self.force[idx], self.torque[idx],
                        [self.source[i] for i in idx], [self.label[i] for i in idx])

    def of_source(self, source: str) -> "Wrenches":
        return self.select(np.array([s == source for s in self.source], dtype=bool))


@dataclass
class Episode:
    """One demonstration between explicit start and end (or abort) events."""

    index: int
    status: str                      # "complete" | "aborted" | "discarded" | "incomplete" (no end event)
    t_start: float
    t_end: float
    t: np.ndarray                    # (T,) s, recording clock
    ee_position: np.ndarray          # (T, 3) m, world
    ee_orientation: np.ndarray       # (T, 4) x, y, z, w
    ee_velocity: np.ndarray          # (T, 3) m/s, world
    joint_names: list[str]
    q: np.ndarray                    # (T, n) rad
    dq: np.ndarray                   # (T, n) rad/s
    tau: np.ndarray                  # (T, n) N·m
    wrenches: Wrenches
    events: list[EpisodeEvent]
    meta: EpisodeMetadata | None = None
    ee_angular_velocity: np.ndarray | None = None    # (T, 3) rad/s, world

    @property
    def complete(self) -> bool:
        return self.status == "complete"

    @property
    def duration(self) -> float:
        return self.t_end - self.t_start


@dataclass
class TopicStats:
    topic: str
    schema: str
    count: int
    t: np.ndarray                    # (count,) log times, s


@dataclass
class Recording:
    path: Path
    run: RunMetadata
    episodes: list[Episode]
    topics: dict[str, TopicStats]
    wrenches: Wrenches
    events: list[EpisodeEvent]
    size: int

    @property
    def complete_episodes(self) -> list[Episode]:
        return [e for e in self.episodes if e.complete]


def read_recording(path: str | Path, drop_data: Callable[[str], bool] | None = None) -> Recording:
    """Read a complete recording of ours; any problem raises a one-line :class:`RecordingError`."""
    return recording_from_scan(complete_scan(path, drop_data))


def complete_scan(path: str | Path, drop_data: Callable[[str], bool] | None = None) -> Scan:
    """The scan of a complete file (:func:`scan_file`), else the one-line error saying what survives."""
    scan = scan_file(path, drop_data)
    where = str(scan.path)
    if not scan.complete:
        t = scan.last_time
        salvage = (f"{len(scan.messages)} messages up to t={t:.3f}s are intact" if t is not None
                   else "no complete message survives")
        raise RecordingError(f"{where}: truncated or corrupt MCAP ({scan.problem}); {salvage}; "
                             f"salvage with: collect repair {where} -o FIXED.mcap")
    return scan


def recording_from_scan(scan: Scan) -> Recording:
    """Decode a scan (complete, or a repaired prefix) into a :class:`Recording`."""
    where = str(scan.path)
    runs = [m for m in scan.metadata if m.name == RUN_METADATA]
    if not runs:
        topics = sorted({c.topic for c in scan.channels.values()})
        shown = ", ".join(topics[:4]) + (", ..." if len(topics) > 4 else "") if topics else "none"
        raise RecordingError(f"{where}: not an lfd-panda recording (no '{RUN_METADATA}' metadata; "
                             f"topics: {shown})")
    run = RunMetadata.from_record(runs[0].metadata, where)
    keys = Keys(run.robot)
    state_topic, wrench_topic = topic(keys.state), topic(keys.wrench_external)
    by_topic: dict[str, list[Message]] = {}
    for m in scan.messages:
        by_topic.setdefault(scan.topic_of(m), []).append(m)
    channel_schema = {c.topic: (scan.schemas[c.schema_id].name if c.schema_id in scan.schemas else "")
                      for c in scan.channels.values()}
    for name, want in ((state_topic, RobotState.SCHEMA_NAME), (EPISODES_TOPIC, EpisodeEvent.SCHEMA_NAME)):
        if name not in channel_schema:
            raise RecordingError(f"{where}: not an lfd-panda recording (no {name} channel)")
        if channel_schema[name] != want:
            raise RecordingError(f"{where}: {name} has schema {channel_schema[name]!r}, expected {want}")
    for c in scan.channels.values():
        if c.topic in (state_topic, EPISODES_TOPIC, wrench_topic) and c.message_encoding != MESSAGE_ENCODING:
            raise RecordingError(f"{where}: {c.topic} uses message encoding {c.message_encoding!r}, "
                                 f"expected {MESSAGE_ENCODING}")

    states = [_decode(RobotState, m, state_topic, where) for m in _by_time(by_topic.get(state_topic, []))]
    events = [_decode(EpisodeEvent, m, EPISODES_TOPIC, where) for m in _by_time(by_topic.get(EPISODES_TOPIC, []))]
    wrench_msgs = [_decode(WrenchStamped, m, wrench_topic, where) for m in _by_time(by_topic.get(wrench_topic, []))]
    wrenches = Wrenches(
        t=np.array([w.t for w in wrench_msgs], dtype=float),
        force=np.array([w.force for w in wrench_msgs], dtype=float).reshape(-1, 3),
        torque=np.array([w.torque for w in wrench_msgs], dtype=float).reshape(-1, 3),
        source=[w.source for w in wrench_msgs], label=[w.label for w in wrench_msgs])
    episode_meta = {}
    for m in scan.metadata:
        if m.name == EPISODE_METADATA:
            em = EpisodeMetadata.from_record(m.metadata, where)
            episode_meta[em.index] = em
    topics = {name: TopicStats(name, channel_schema.get(name, ""), len(msgs),
                               np.array(sorted(m.log_time for m in msgs), dtype=np.int64) * 1e-9)
              for name, msgs in by_topic.items()}
    for c in scan.channels.values():  # channels registered but never written still show up
        topics.setdefault(c.topic, TopicStats(c.topic, channel_schema[c.topic], 0, np.zeros(0)))
    episodes = [_episode(i, status, evs, states, wrenches, episode_meta.get(i))
                for i, status, evs in _episode_spans(events, where)]
    return Recording(path=scan.path, run=run, episodes=episodes, topics=topics, wrenches=wrenches,
                     events=events, size=scan.size)


def _by_time(msgs: list[Message]) -> list[Message]:
    return sorted(msgs, key=lambda m: m.log_time)   # stable: equal times keep file order


def _decode(cls, m: Message, name: str, where: str):
    try:
        return cls.decode(m.data, name)        # the same boundary as the zenoh payloads
    except MessageError as e:
        detail = str(e).removeprefix(f"{name}: ")
        raise RecordingError(f"{where}: malformed message on {name} at t={m.log_time * 1e-9:.3f}s "
                             f"({detail})") from None


def _episode_spans(events: list[EpisodeEvent], where: str) -> list[tuple[int, str, list[EpisodeEvent]]]:
    """(index, status, [start, end]) per episode, from the explicit events in time order."""
    spans: list[tuple[int, str, list[EpisodeEvent]]] = []
    open_ev: EpisodeEvent | None = None
    for ev in events:
        if ev.event == "start":
            if open_ev is not None:  # a new start before an end: the previous one never finished
                spans.append((open_ev.episode, "incomplete", [open_ev, ev]))
            open_ev = ev
        elif ev.event == "discard" and (open_ev is None or open_ev.episode != ev.episode):
            # the verdict on a finished episode: the latest complete one of that index
            done = [k for k, sp in enumerate(spans) if sp[0] == ev.episode and sp[1] == "complete"]
            if not done:
                raise RecordingError(f"{where}: /episodes discards episode {ev.episode} at t={ev.t:.3f}s, "
                                     "which has no complete span")
            index, _, evs = spans[done[-1]]
            spans[done[-1]] = (index, "discarded", evs + [ev])
        else:
            if open_ev is None or open_ev.episode != ev.episode:
                raise RecordingError(f"{where}: /episodes has '{ev.event}' of episode {ev.episode} "
                                     f"at t={ev.t:.3f}s without its start")
            status = {"end": "complete", "abort": "aborted", "discard": "discarded"}[ev.event]
            spans.append((ev.episode, status, [open_ev, ev]))
            open_ev = None
    if open_ev is not None:
        spans.append((open_ev.episode, "incomplete", [open_ev]))
    return spans


def _episode(index: int, status: str, evs: list[EpisodeEvent], states: list[RobotState],
             wrenches: Wrenches, meta: EpisodeMetadata | None) -> Episode:
    t0 = evs[0].t
    t1 = evs[1].t if len(evs) > 1 else (states[-1].t if states else t0)
    sel = [s for s in states if t0 <= s.t <= t1]
    n = len(sel[0].q) if sel else 0

    def arr(get, width: int) -> np.ndarray:
        return np.array([get(s) for s in sel], dtype=float).reshape(-1, width)

    return Episode(
        index=index, status=status, t_start=t0, t_end=t1,
        t=np.array([s.t for s in sel], dtype=float),
        ee_position=arr(lambda s: s.ee_position, 3),
        ee_orientation=arr(lambda s: s.ee_orientation, 4),
        ee_velocity=arr(lambda s: s.ee_linear_velocity, 3),
        joint_names=list(sel[0].joint_names) if sel else [],
        q=arr(lambda s: s.q, n), dq=arr(lambda s: s.dq, n), tau=arr(lambda s: s.tau, n),
        wrenches=wrenches.select((wrenches.t >= t0) & (wrenches.t <= t1)),
        events=evs, meta=meta, ee_angular_velocity=arr(lambda s: s.ee_angular_velocity, 3))
