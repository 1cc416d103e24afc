"""Writing recordings: a thin, crash-safe layer over ``mcap.writer.Writer``.

A recording is an MCAP file with JSON messages (``json`` message encoding, ``jsonschema`` schema
encoding). Every schema comes from :mod:`sim.bus.messages` (one schema, one place), so the file opens in
Foxglove and its payloads are the zenoh payloads of the matching keys. What makes a file *ours*:

* a metadata record ``lfd.run`` (:class:`RunMetadata`: task, kind, task frame, plane, target, rate,
  seed, software version, start time) written first, so it survives truncation;
* explicit episode boundaries: ``lfd.EpisodeEvent`` start/end/abort messages on ``/episodes`` and one
  ``lfd.episode`` metadata record per finished episode (never inferred from gaps);
* ``/panda/state`` (``lfd.RobotState``) samples, the single source the reader learns from, for
  kinesthetic, teleoperated and live (zenoh) recordings alike.

Crash safety (DESIGN §5): the mcap writer buffers a whole chunk in memory, so :class:`RecordingWriter`
calls ``Writer.flush`` at least every ``flush_every_s`` seconds of wall-clock time and at each episode
end; a crash loses at most that much, and ``collect repair`` salvages the rest.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from mcap.writer import CompressionType, Writer

from sim.bus.messages import (
    EPISODES_TOPIC,
    LOG_TOPIC,
    TF_TOPIC,
    EpisodeEvent,
    Keys,
    Message,
    RobotState,
    TwistInFrame,
    VelocityCommand,
    WrenchStamped,
    log as log_message,
    parse_json,
    schema_of,
    topic,
)
from sim.version import PACKAGE, package_version

MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
PROFILE = ""                      # no ROS profile: plain JSON
RUN_METADATA = "lfd.run"          # metadata record names
EPISODE_METADATA = "lfd.episode"
CHUNK_SIZE = 256 * 1024           # small chunks bound what a crash can lose between flushes
FLUSH_EVERY_S = 1.0

RECORDING_SOURCES = ("kinesthetic", "teleop", "zenoh")
_ENCODER = json.JSONEncoder(separators=(",", ":"), allow_nan=False)   # one instance: no per-message set-up


class RecordingError(ValueError):
    """A recording that cannot be written or read; the message names the file and the problem."""


def software_version() -> str:
    version = package_version()
    return f"{PACKAGE} {version}" if version else f"{PACKAGE} (not installed)"


def standard_channels(keys: Keys = Keys()) -> dict[str, str]:
    """Topic -> schema name of every channel a recording of ``keys.robot`` may carry."""
    return {
        topic(keys.state): RobotState.SCHEMA_NAME,
        topic(keys.joint_states): "foxglove.JointStates",
        topic(keys.ee_pose): "foxglove.PoseInFrame",
        topic(keys.ee_twist): TwistInFrame.SCHEMA_NAME,
        TF_TOPIC: "foxglove.FrameTransforms",
        topic(keys.wrench_external): WrenchStamped.SCHEMA_NAME,
        topic(keys.cmd_ee_velocity): VelocityCommand.SCHEMA_NAME,
        EPISODES_TOPIC: EpisodeEvent.SCHEMA_NAME,
        LOG_TOPIC: "foxglove.Log",
    }


@dataclass
class RunMetadata:
    """The ``lfd.run`` metadata record: what the recording is of, and how to learn from it.

    ``frame_origin`` (3,) and ``frame_axes`` (k rows of 3: one orthonormal world vector per task
    axis, the JSON form ``learn`` reads) define the task frame: ``z_j = axes_j · (x − origin)``;
    ``target`` (k,) is in that frame (point-to-point: the goal; periodic: the cycle's centre).
    ``plane`` describes the task plane in words. Units are metres.
    """

    task: str
    kind: str                                   # "discrete" | "periodic"
    frame_origin: list[float]
    frame_axes: list[list[float]]
    plane: str
    target: list[float]
    rate: float                                 # sampling rate of /panda/state, Hz
    seed: int
    source: str = "kinesthetic"                 # kinesthetic | teleop | zenoh
    robot: str = Keys().robot
    software: str = field(default_factory=software_version)
    started: str = field(default_factory=lambda: datetime.now(timezone.utc).isoformat(timespec="seconds"))
    extra: dict[str, Any] = field(default_factory=dict)   # task/teacher/push settings, for the record

    _JSON_FIELDS = ("frame_origin", "frame_axes", "target", "extra")

    def to_record(self) -> dict[str, str]:
        """MCAP metadata values are strings: structured fields as JSON, the rest as text."""
        d = asdict(self)
        return {k: json.dumps(v) if k in self._JSON_FIELDS else str(v) for k, v in d.items()}

    @classmethod
    def from_record(cls, d: dict[str, str], where: str) -> "RunMetadata":
        try:
            values: dict[str, Any] = {k: parse_json(d[k], f"{k}") for k in cls._JSON_FIELDS if k in d}
            values.update(task=d["task"], kind=d["kind"], plane=d["plane"], rate=float(d["rate"]),
                          seed=int(d["seed"]), source=d.get("source", "kinesthetic"),
                          robot=d.get("robot", Keys().robot), software=d.get("software", ""),
                          started=d.get("started", ""))
            run = cls(**values)
            run.check(where)
        except KeyError as e:
            raise RecordingError(f"{where}: run metadata lacks '{e.args[0]}'") from None
        except RecordingError:
            raise
        except (ValueError, TypeError) as e:       # MessageError (a ValueError) from parse_json too
            raise RecordingError(f"{where}: run metadata is malformed ({e})") from None
        return run

    def check(self, where: str) -> None:
        """Reject metadata a learner would silently misread (wrong shapes, non-finite numbers)."""
        def bad(msg: str) -> RecordingError:
            return RecordingError(f"{where}: run metadata: {msg}")
        if self.kind not in ("discrete", "periodic"):
            raise bad(f"kind must be 'discrete' or 'periodic', got {self.kind!r}")
        if len(self.frame_origin) != 3:
            raise bad(f"frame origin must have 3 values, got {len(self.frame_origin)}")
        if not 1 <= len(self.frame_axes) <= 3 or any(len(r) != 3 for r in self.frame_axes):
            raise bad("frame axes must be k = 1..3 world vectors of 3 values (one per task axis)")
        if len(self.target) != len(self.frame_axes):
            raise bad(f"target has {len(self.target)} values, the task frame has {len(self.frame_axes)} axes")
        numbers = [*self.frame_origin, *sum(self.frame_axes, []), *self.target, self.rate]
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in numbers):
            raise bad("non-finite or non-numeric value in frame, target or rate")
        if self.rate <= 0:
            raise bad(f"rate must be > 0, got {self.rate}")
        a = np.asarray(self.frame_axes, dtype=float)
        if not np.allclose(a @ a.T, np.eye(len(a)), atol=1e-6):
            raise bad("frame axes are not orthonormal")

    @property
    def task_dim(self) -> int:
        return len(self.frame_axes)

    def to_task(self, x: np.ndarray) -> np.ndarray:
        """World positions (..., 3) -> task coordinates (..., k)."""
        return (np.asarray(x, dtype=float) - np.asarray(self.frame_origin)) @ np.asarray(self.frame_axes).T

    @property
    def target_world(self) -> list[float]:
        return (np.asarray(self.frame_origin) + np.asarray(self.target) @ np.asarray(self.frame_axes)).tolist()


@dataclass
class EpisodeMetadata:
    """The ``lfd.episode`` metadata record written when an episode ends (or is aborted, or discarded)."""

    index: int
    event: str                 # "end" | "abort" | "discard"
    t_start: float
    t_end: float
    samples: int
    settings: dict[str, Any] = field(default_factory=dict)   # e.g. the teacher's per-demo variation

    def to_record(self) -> dict[str, str]:
        return {"index": str(self.index), "event": self.event, "t_start": repr(self.t_start),
                "t_end": repr(self.t_end), "samples": str(self.samples),
                "settings": json.dumps(self.settings)}

    @classmethod
    def from_record(cls, d: dict[str, str], where: str) -> "EpisodeMetadata":
        try:
            return cls(index=int(d["index"]), event=d["event"], t_start=float(d["t_start"]),
                       t_end=float(d["t_end"]), samples=int(d["samples"]),
                       settings=parse_json(d.get("settings", "{}"), "settings"))
        except (KeyError, ValueError, TypeError) as e:
            raise RecordingError(f"{where}: malformed episode metadata ({e})") from None


def to_ns(t: float) -> int:
    return int(round(t * 1e9))


class RecordingWriter:
    """Append messages to a new MCAP recording; finalises (summary, footer) on exit, even on errors.

    >>> with RecordingWriter("run.mcap", run) as w:
    ...     w.start_episode(0, t)
    ...     w.write("/panda/state", "lfd.RobotState", state, t)
    ...     w.end_episode(t_end)
    """

    def __init__(self, path: str | Path, run: RunMetadata, *, keys: Keys = Keys(),
                 chunk_size: int = CHUNK_SIZE, flush_every_s: float = FLUSH_EVERY_S,
                 compression: CompressionType = CompressionType.ZSTD):
        self.path = Path(path)
        run.check(str(self.path))
        self.run = run
        self.keys = keys
        self.flush_every_s = flush_every_s
        try:
            self._stream: BinaryIO = open(self.path, "wb")
        except OSError as e:
            raise RecordingError(f"{self.path}: cannot write ({e.strerror})") from None
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=compression)
        with self._disk():
            self._writer.start(profile=PROFILE, library=software_version())
        self._schema_ids: dict[str, int] = {}
        self._channel_ids: dict[str, int] = {}
        self._channel_schema: dict[str, str] = {}
        self._sequence: dict[int, int] = {}
        self._last_flush = time.monotonic()
        self._open_episode: tuple[int, float] | None = None
        self._finished: list[tuple] = []     # (index, t0, t1, samples, settings) of episodes a discard may take back
        self._episode_samples = 0
        self._state_topic = topic(keys.state)
        self._last_t = 0.0
        self.closed = False
        self.message_count = 0
        with self._disk():
            self._writer.add_metadata(RUN_METADATA, run.to_record())
        # Register every standard channel up front: schemas and channels then sit in the first chunk
        # and a Foxglove user sees the full topic list even for a short file.
        for name, schema_name in standard_channels(keys).items():
            self._channel(name, schema_name)
        self.flush()

    # ------------------------------------------------------------ channels
    def _channel(self, name: str, schema_name: str) -> int:
        cid = self._channel_ids.get(name)
        if cid is not None:
            if self._channel_schema[name] != schema_name:
                raise RecordingError(f"{self.path}: topic {name} is {self._channel_schema[name]}, "
                                     f"cannot write {schema_name} on it")
            return cid
        sid = self._schema_ids.get(schema_name)
        if sid is None:
            try:
                schema = schema_of(schema_name)
            except KeyError:
                raise RecordingError(f"{self.path}: unknown schema {schema_name!r} for {name}") from None
            sid = self._writer.register_schema(schema_name, SCHEMA_ENCODING, json.dumps(schema).encode())
            self._schema_ids[schema_name] = sid
        cid = self._writer.register_channel(name, MESSAGE_ENCODING, sid)
        self._channel_ids[name], self._channel_schema[name] = cid, schema_name
        self._sequence[cid] = 0
        return cid

    # ------------------------------------------------------------ writing
    def write(self, name: str, schema_name: str, payload: dict | Message | bytes, t: float) -> None:
        """Write one message at time ``t`` (seconds; log and publish time)."""
        if self.closed:
            raise RecordingError(f"{self.path}: write after close")
        cid = self._channel(name, schema_name)
        try:
            if isinstance(payload, Message):
                data = _ENCODER.encode(payload.to_json()).encode()
            elif isinstance(payload, (bytes, bytearray)):
                data = bytes(payload)
            else:
                data = _ENCODER.encode(payload).encode()
        except (ValueError, TypeError) as e:     # NaN/inf or a non-JSON value: never write invalid JSON
            raise RecordingError(f"{self.path}: cannot encode a message on {name} at t={t:.3f}s ({e})") from None
        ns = to_ns(t)
        with self._disk():
            self._writer.add_message(cid, log_time=ns, data=data, publish_time=ns,
                                     sequence=self._sequence[cid])
        self._sequence[cid] += 1
        self.message_count += 1
        self._last_t = max(self._last_t, t)
        if name == self._state_topic and self._open_episode is not None:
            self._episode_samples += 1
        if time.monotonic() - self._last_flush >= self.flush_every_s:
            self.flush()

    def log(self, t: float, level: str, text: str, name: str = "collect") -> None:
        self.write(LOG_TOPIC, "foxglove.Log", log_message(t, level, text, name), t)

    def start_episode(self, index: int, t: float, task: str | None = None, note: str = "") -> None:
        if self._open_episode is not None:
            raise RecordingError(f"{self.path}: episode {self._open_episode[0]} is still open")
        self._open_episode = (index, t)
        self._episode_samples = 0
        ev = EpisodeEvent(t=t, episode=index, event="start", task=task or self.run.task, note=note)
        self.write(EPISODES_TOPIC, EpisodeEvent.SCHEMA_NAME, ev, t)

    def end_episode(self, t: float, *, aborted: bool = False, note: str = "",
                    settings: dict[str, Any] | None = None) -> None:
        """Close the open episode (``abort``: excluded from learning) and flush to disk."""
        if self._open_episode is None:
            raise RecordingError(f"{self.path}: no episode is open")
        index, t0 = self._open_episode
        event = "abort" if aborted else "end"
        self.write(EPISODES_TOPIC, EpisodeEvent.SCHEMA_NAME,
                   EpisodeEvent(t=t, episode=index, event=event, task=self.run.task, note=note), t)
        with self._disk():
            self._writer.add_metadata(EPISODE_METADATA, EpisodeMetadata(
                index=index, event=event, t_start=t0, t_end=t, samples=self._episode_samples,
                settings=settings or {}).to_record())
        self._open_episode = None
        if not aborted:
            self._finished.append((index, t0, t, self._episode_samples, settings or {}))
        self.flush()

    def discard_episode(self, t: float, note: str = "", settings: dict[str, Any] | None = None) -> int | None:
        """A person's verdict: discard the open episode, else the last finished one not yet discarded.

        Writes a ``discard`` event (and the episode's metadata record again, event ``discard``); the
        reader then gives that episode the status ``discarded`` and no learner uses it. Returns the
        episode's index, None when there is nothing to discard. ``settings``: the metadata settings of an
        open episode being discarded (a finished one keeps those of its end)."""
        if self._open_episode is not None:
            index, t0 = self._open_episode
            t1, samples, settings = t, self._episode_samples, settings or {}
            self._open_episode = None
        elif self._finished:
            index, t0, t1, samples, settings = self._finished.pop()
        else:
            return None
        self.write(EPISODES_TOPIC, EpisodeEvent.SCHEMA_NAME,
                   EpisodeEvent(t=max(t, t1), episode=index, event="discard", task=self.run.task, note=note),
                   max(t, t1))
        with self._disk():
            self._writer.add_metadata(EPISODE_METADATA, EpisodeMetadata(
                index=index, event="discard", t_start=t0, t_end=t1, samples=samples, settings=settings).to_record())
        self.flush()
        return index

    @property
    def open_episode(self) -> int | None:
        return None if self._open_episode is None else self._open_episode[0]

    def flush(self) -> None:
        """Write the chunk in progress to disk (a crash after this loses nothing written so far)."""
        with self._disk():
            self._writer.flush()
            self._stream.flush()
        self._last_flush = time.monotonic()

    @contextlib.contextmanager
    def _disk(self):
        """Disk errors (a full disk, a vanished device) name the file."""
        try:
            yield
        except OSError as e:
            raise RecordingError(f"{self.path}: cannot write ({e.strerror or e})") from None

    def close(self) -> None:
        if self.closed:
            return
        try:
            if self._open_episode is not None:  # an exception inside an episode: never leave it open
                self.end_episode(self._last_t, aborted=True, note="recording stopped inside the episode")
        finally:
            self.closed = True
        try:
            with self._disk():
                self._writer.finish()
        finally:
            with contextlib.suppress(OSError):     # the error, if any, was raised above
                self._stream.close()

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
