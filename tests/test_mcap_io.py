"""RecordingWriter: channels from sim.bus.messages, run/episode metadata, flushes, finalisation on errors."""

import json
import shutil

import pytest
from mcap.reader import make_reader

from collect.mcap_io import (
    EPISODE_METADATA,
    RUN_METADATA,
    RecordingError,
    RecordingWriter,
    RunMetadata,
    standard_channels,
)
from collect.reader import read_recording, scan_file
from sim.bus.messages import RobotState, WrenchStamped, joint_states, schema_of

NAMES = [f"panda_joint{i}" for i in range(1, 8)]


def run_meta(**kw) -> RunMetadata:
    d = dict(task="reach", kind="discrete", frame_origin=[0.5, 0.0, 0.2],
             frame_axes=[[1, 0, 0], [0, 1, 0], [0, 0, 1]], plane="none", target=[0.0, 0.0, 0.0],
             rate=100.0, seed=3)
    d.update(kw)
    return RunMetadata(**d)


def state(t: float, k: int) -> RobotState:
    return RobotState(t=t, seq=k, joint_names=NAMES, q=[0.1 * k] * 7, dq=[0.0] * 7, tau=[0.0] * 7,
                      ee_position=[0.5 + 0.001 * k, 0.0, 0.2], ee_orientation=[0, 0, 0, 1],
                      ee_linear_velocity=[0.1, 0, 0], ee_angular_velocity=[0, 0, 0])


def write_episode(w: RecordingWriter, index: int, t0: float, n: int = 20) -> float:
    w.start_episode(index, t0)
    for k in range(n):
        t = t0 + k * 0.01
        w.write("/panda/state", "lfd.RobotState", state(t, k), t)
        w.write("/panda/joint_states", "foxglove.JointStates", joint_states(t, NAMES, [0] * 7, [0] * 7, [0] * 7), t)
    w.end_episode(t0 + (n - 1) * 0.01)
    return t0 + n * 0.01


def test_file_opens_with_mcaps_own_seeking_reader_and_carries_the_schemas_of_sim_messages(tmp_path):
    path = tmp_path / "run.mcap"
    with RecordingWriter(path, run_meta()) as w:
        t = write_episode(w, 0, 0.0)
        write_episode(w, 1, t + 0.5)
        w.log(t, "info", "hello")
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == 2 * 40 + 4 + 1
        topics = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        assert set(topics) == set(standard_channels())
        for name, schema in topics.items():
            assert schema.encoding == "jsonschema"
            assert json.loads(schema.data) == schema_of(standard_channels()[name])   # one schema, one place
        assert all(c.message_encoding == "json" for c in summary.channels.values())
        meta = {m.name: m for m in reader.iter_metadata()}
    run = meta[RUN_METADATA].metadata
    assert run["task"] == "reach" and run["kind"] == "discrete" and run["seed"] == "3"
    assert json.loads(run["frame_origin"]) == [0.5, 0.0, 0.2] and run["software"].startswith("lfd-panda")
    assert run["started"] and run["rate"] == "100.0"
    episodes = [m for m in scan_file(path).metadata if m.name == EPISODE_METADATA]
    assert [m.metadata["index"] for m in episodes] == ["0", "1"]
    assert episodes[0].metadata["samples"] == "20" and episodes[0].metadata["event"] == "end"


def test_each_episode_end_is_on_disk_before_the_file_is_closed(tmp_path):
    path, crash = tmp_path / "run.mcap", tmp_path / "crash.mcap"
    w = RecordingWriter(path, run_meta(), flush_every_s=3600.0)   # only the episode end flushes
    t = write_episode(w, 0, 0.0)
    w.start_episode(1, t)
    w.write("/panda/state", "lfd.RobotState", state(t, 0), t)
    shutil.copy(path, crash)        # what a crash (kill -9) would leave right now
    w.close()
    scan = scan_file(crash)
    assert not scan.complete
    topics = [scan.topic_of(m) for m in scan.messages]
    assert topics.count("/panda/state") == 20 and topics.count("/episodes") == 2


def test_periodic_flush_writes_messages_without_an_episode_end(tmp_path):
    path, crash = tmp_path / "run.mcap", tmp_path / "crash.mcap"
    w = RecordingWriter(path, run_meta(), flush_every_s=0.0)
    w.start_episode(0, 0.0)
    for k in range(5):
        w.write("/panda/state", "lfd.RobotState", state(k * 0.01, k), k * 0.01)
    shutil.copy(path, crash)
    w.close()
    assert sum(scan_file(crash).topic_of(m) == "/panda/state" for m in scan_file(crash).messages) == 5


def test_an_exception_inside_the_context_still_finalises_and_aborts_the_open_episode(tmp_path):
    path = tmp_path / "run.mcap"
    with pytest.raises(RuntimeError):
        with RecordingWriter(path, run_meta()) as w:
            t = write_episode(w, 0, 0.0)
            w.start_episode(1, t)
            w.write("/panda/state", "lfd.RobotState", state(t, 0), t)
            raise RuntimeError("boom")
    assert scan_file(path).complete
    rec = read_recording(path)
    assert [e.status for e in rec.episodes] == ["complete", "aborted"]


def test_unknown_schema_or_mismatched_topic_or_bad_metadata_are_refused(tmp_path):
    with RecordingWriter(tmp_path / "a.mcap", run_meta()) as w:
        with pytest.raises(RecordingError, match="unknown schema"):
            w.write("/x", "my.Thing", {"a": 1}, 0.0)
        with pytest.raises(RecordingError, match="/panda/state is lfd.RobotState"):
            w.write("/panda/state", "lfd.WrenchStamped", WrenchStamped(t=0.0, force=[0, 0, 0]), 0.0)
        with pytest.raises(RecordingError, match="no episode is open"):
            w.end_episode(0.0)
    with pytest.raises(RecordingError, match="target has 3 values"):
        RecordingWriter(tmp_path / "b.mcap", run_meta(frame_axes=[[1, 0, 0], [0, 1, 0]]))
    with pytest.raises(RecordingError, match="not orthonormal"):
        RecordingWriter(tmp_path / "d.mcap", run_meta(frame_axes=[[1, 0, 0], [1, 1, 0], [0, 0, 1]]))
    with pytest.raises(RecordingError, match="kind must be"):
        RecordingWriter(tmp_path / "c.mcap", run_meta(kind="wobbly"))
    with pytest.raises(RecordingError, match="cannot write"):
        RecordingWriter(tmp_path / "no" / "dir.mcap", run_meta())


def test_run_metadata_round_trips_through_its_record():
    m = run_meta(extra={"pushes": "human"})
    back = RunMetadata.from_record(m.to_record(), "x.mcap")
    assert back == m
    with pytest.raises(RecordingError, match="x.mcap: run metadata lacks 'task'"):
        RunMetadata.from_record({k: v for k, v in m.to_record().items() if k != "task"}, "x.mcap")
