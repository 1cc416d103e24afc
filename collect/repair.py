"""``collect repair``: salvage a truncated or corrupt recording into a valid MCAP file.

The sequential scan (:func:`collect.reader.scan_file`) keeps every record up to the first broken one
— every complete chunk, with the schemas, channels and metadata records it has seen. They are
rewritten as a fresh, finalised file (summary, indexes, footer). The one record added is the end of
the episode that was open when the recording stopped (a killed recorder): it is closed at its last
state with an ``abort`` event and an ``lfd.episode`` record saying so — ``collect export`` and
``learn fit`` then skip it unless asked (``--include-aborted``). Nothing else is invented.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from mcap.writer import CompressionType, Writer

from collect.mcap_io import (CHUNK_SIZE, EPISODE_METADATA, RUN_METADATA, EpisodeMetadata, RecordingError,
                             software_version, to_ns)
from collect.reader import Recording, Scan, recording_from_scan, scan_file
from sim.bus.messages import EPISODES_TOPIC, EpisodeEvent

CLOSE_NOTE = "closed by collect repair: the recording ended inside this episode"


@dataclass
class RepairReport:
    in_path: Path
    out_path: Path
    was_complete: bool
    problem: str                      # why the input's scan stopped ("" when it was complete)
    bytes_kept: int                   # intact prefix of the input
    bytes_total: int
    messages_kept: int
    metadata_kept: int
    topics: dict[str, int]            # messages kept per topic
    last_good_time: float | None      # latest message time kept, s
    ours: bool                        # an lfd-panda recording (has run metadata)
    episodes_complete: list[int] = field(default_factory=list)
    episodes_incomplete: list[int] = field(default_factory=list)
    episodes_aborted: list[int] = field(default_factory=list)
    closed: tuple[int, float] | None = None    # (episode, time) closed by the repair, marked aborted

    def summary(self) -> str:
        lines = [f"{self.in_path} -> {self.out_path}"]
        if self.was_complete:
            lines.append("input was complete: nothing lost, file rewritten")
        else:
            lost = self.bytes_total - self.bytes_kept
            lines.append(f"input was damaged: {self.problem}")
            lines.append(f"kept bytes 0..{self.bytes_kept} of {self.bytes_total} (lost the last {lost} bytes)")
        t = "-" if self.last_good_time is None else f"{self.last_good_time:.3f}s"
        lines.append(f"kept {self.messages_kept} messages, {self.metadata_kept} metadata records; "
                     f"last good time {t}")
        for name, n in sorted(self.topics.items()):
            lines.append(f"  {name:28s} {n:8d}")
        if self.ours:
            lines.append(f"episodes: {len(self.episodes_complete)} complete {self.episodes_complete}, "
                         f"{len(self.episodes_incomplete)} incomplete {self.episodes_incomplete} (end lost), "
                         f"{len(self.episodes_aborted)} aborted {self.episodes_aborted}")
            if self.closed is not None:
                lines.append(f"episode {self.closed[0]} was open when the recording stopped: closed at its last "
                             f"state (t={self.closed[1]:.3f}s) and marked aborted; learn from it with "
                             f"--include-aborted")
        else:
            lines.append("no lfd-panda run metadata survived: episodes unknown")
        return "\n".join(lines)


def repair(in_path: str | Path, out_path: str | Path) -> RepairReport:
    """Rewrite the intact part of ``in_path`` as a valid MCAP file at ``out_path``."""
    in_path, out_path = Path(in_path), Path(out_path)
    if in_path.exists() and out_path.exists() and os.path.samefile(in_path, out_path):
        raise RecordingError(f"{out_path}: the output must differ from the input")
    scan = scan_file(in_path)
    ours = any(m.name == RUN_METADATA for m in scan.metadata)
    rec = None
    if ours:
        try:
            rec = recording_from_scan(scan)
        except RecordingError:  # salvaged but not decodable as ours: still a valid MCAP file
            ours = False
    closing = _closing(scan, rec) if rec is not None else None
    _write(scan, out_path, closing)
    report = RepairReport(
        in_path=in_path, out_path=out_path, was_complete=scan.complete, problem=scan.problem,
        bytes_kept=scan.good_bytes, bytes_total=scan.size, messages_kept=len(scan.messages),
        metadata_kept=len(scan.metadata), topics=_topic_counts(scan), last_good_time=scan.last_time, ours=ours,
        closed=None if closing is None else (closing[1].episode, closing[1].t))
    if rec is not None:
        for e in rec.episodes:
            status = "aborted" if closing is not None and e is rec.episodes[-1] else e.status
            {"complete": report.episodes_complete, "incomplete": report.episodes_incomplete,
             "aborted": report.episodes_aborted}[status].append(e.index)
    return report


def _closing(scan: Scan, rec: Recording) -> tuple[int, EpisodeEvent, EpisodeMetadata] | None:
    """(channel, abort event, episode record) closing the episode left open at the end, if any."""
    last = rec.episodes[-1] if rec.episodes else None
    if last is None or last.status != "incomplete" or len(last.events) != 1:
        return None                    # nothing open at the end (a start-before-end stays as it is)
    channel = next(cid for cid, c in scan.channels.items() if c.topic == EPISODES_TOPIC)
    t_end = float(last.t[-1]) if last.t.size else last.t_start
    event = EpisodeEvent(t=t_end, episode=last.index, event="abort", task=rec.run.task, note=CLOSE_NOTE)
    meta = EpisodeMetadata(index=last.index, event="abort", t_start=last.t_start, t_end=t_end,
                           samples=int(last.t.size), settings={"closed_by": "collect repair"})
    return channel, event, meta


def _topic_counts(scan: Scan) -> dict[str, int]:
    counts = {c.topic: 0 for c in scan.channels.values()}
    for m in scan.messages:
        counts[scan.topic_of(m)] += 1
    return counts


def _write(scan: Scan, out_path: Path, closing: tuple[int, EpisodeEvent, EpisodeMetadata] | None) -> None:
    try:
        stream = open(out_path, "wb")
    except OSError as e:
        raise RecordingError(f"{out_path}: cannot write ({e.strerror})") from None
    try:
        with stream:
            w = Writer(stream, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
            profile = scan.header.profile if scan.header else ""
            w.start(profile=profile, library=f"{software_version()} (collect repair)")
            # metadata first: the run record then leads the file again, as the recorder wrote it
            for m in scan.metadata:
                w.add_metadata(m.name, dict(m.metadata))
            schema_ids = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in scan.schemas.items()}
            channel_ids = {cid: w.register_channel(c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0),
                                                   dict(c.metadata))
                           for cid, c in scan.channels.items()}
            for m in scan.messages:
                w.add_message(channel_ids[m.channel_id], log_time=m.log_time, data=m.data,
                              publish_time=m.publish_time, sequence=m.sequence)
            if closing is not None:
                cid, event, meta = closing
                sequence = 1 + max((m.sequence for m in scan.messages if m.channel_id == cid), default=-1)
                ns = to_ns(event.t)
                w.add_message(channel_ids[cid], log_time=ns, data=event.encode(), publish_time=ns, sequence=sequence)
                w.add_metadata(EPISODE_METADATA, meta.to_record())
            w.finish()
    except OSError as e:      # a full disk: the file named, not a bare errno
        raise RecordingError(f"{out_path}: cannot write ({e.strerror or e})") from None
