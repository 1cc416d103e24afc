"""read_recording: episodes from explicit events, exact values back, one-line errors for bad files."""

import subprocess
import sys

import numpy as np
import pytest
from mcap.writer import Writer

from collect.mcap_io import RecordingError, RecordingWriter, RunMetadata
from collect.reader import read_recording, scan_file
from sim.bus.messages import EpisodeEvent, RobotState, WrenchStamped

NAMES = [f"panda_joint{i}" for i in range(1, 8)]
RUN = dict(task="lasa:Angle", kind="discrete", frame_origin=[0.5, 0.0, 0.1],
           frame_axes=[[1, 0, 0], [0, 1, 0]], plane="table", target=[0.0, 0.0], rate=100.0, seed=0)


def state(t: float, x: float) -> RobotState:
    return RobotState(t=t, seq=int(round(t * 100)), joint_names=NAMES, q=[x] * 7, dq=[0.0] * 7, tau=[1.0] * 7,
                      ee_position=[x, 2 * x, 0.1], ee_orientation=[1, 0, 0, 0],
                      ee_linear_velocity=[0.1, 0.2, 0.0], ee_angular_velocity=[0, 0, 0])


def write(path, episodes, *, push_at=None):
    """episodes: list of (t0, n, how) with how in end|abort|open; samples every 10 ms."""
    with RecordingWriter(path, RunMetadata(**RUN)) as w:
        for i, (t0, n, how) in enumerate(episodes):
            if how == "open":   # a recorder that never got to write the end (e.g. lost in a crash)
                w.write("/episodes", "lfd.EpisodeEvent", EpisodeEvent(t=t0, episode=i, event="start"), t0)
            else:
                w.start_episode(i, t0)
            for k in range(n):
                t = t0 + 0.01 * k
                w.write("/panda/state", "lfd.RobotState", state(t, 0.5 + 0.001 * k), t)
                w.write("/panda/wrench/external", "lfd.WrenchStamped",
                        WrenchStamped(t=t, force=[1.0, 0, 0], source="teacher"), t)
                if push_at is not None and abs(t - push_at) < 1e-9:
                    w.write("/panda/wrench/external", "lfd.WrenchStamped",
                            WrenchStamped(t=t, force=[0, 20.0, 0], source="push", label="p0"), t)
            if how != "open":
                w.end_episode(t0 + 0.01 * (n - 1), aborted=how == "abort")


def test_values_and_episodes_come_back_exactly(tmp_path):
    path = tmp_path / "run.mcap"
    write(path, [(0.0, 30, "end"), (1.0, 20, "end")], push_at=0.1)
    rec = read_recording(path)
    assert rec.run.task == "lasa:Angle" and rec.run.frame_axes == [[1, 0, 0], [0, 1, 0]]
    assert [(e.index, e.status, e.t.size) for e in rec.episodes] == [(0, "complete", 30), (1, "complete", 20)]
    e = rec.episodes[0]
    np.testing.assert_allclose(e.t, 0.01 * np.arange(30), atol=1e-9)
    np.testing.assert_allclose(e.ee_position[:, 0], 0.5 + 0.001 * np.arange(30))
    np.testing.assert_allclose(e.ee_position[:, 1], 2 * (0.5 + 0.001 * np.arange(30)))
    assert e.q.shape == (30, 7) and e.tau[0, 0] == 1.0 and e.joint_names == NAMES
    assert e.ee_orientation.shape == (30, 4) and e.ee_velocity[0].tolist() == [0.1, 0.2, 0.0]
    pushes = e.wrenches.of_source("push")
    assert pushes.label == ["p0"] and pushes.force.tolist() == [[0.0, 20.0, 0.0]]
    assert e.meta is not None and e.meta.samples == 30
    assert rec.topics["/panda/state"].count == 50


def test_episodes_follow_the_events_not_the_gaps(tmp_path):
    """Two back-to-back episodes without a gap stay two; a long gap inside one does not split it."""
    path = tmp_path / "run.mcap"
    with RecordingWriter(path, RunMetadata(**RUN)) as w:
        w.start_episode(0, 0.0)
        for t in (0.0, 0.01, 0.02, 5.0, 5.01):          # a 5 s gap inside episode 0
            w.write("/panda/state", "lfd.RobotState", state(t, t), t)
        w.end_episode(5.01)
        w.start_episode(1, 5.02)
        for t in (5.02, 5.03):
            w.write("/panda/state", "lfd.RobotState", state(t, t), t)
        w.end_episode(5.03)
    rec = read_recording(path)
    assert [e.t.size for e in rec.episodes] == [5, 2]


def test_aborted_and_unfinished_episodes_are_marked(tmp_path):
    path = tmp_path / "run.mcap"
    write(path, [(0.0, 10, "end"), (1.0, 10, "abort"), (2.0, 10, "open")])
    rec = read_recording(path)
    assert [e.status for e in rec.episodes] == ["complete", "aborted", "incomplete"]
    assert [e.index for e in rec.complete_episodes] == [0]
    assert rec.episodes[2].t.size == 10


def one_line_error(path) -> str:
    with pytest.raises(RecordingError) as info:
        read_recording(path)
    msg = str(info.value)
    assert "\n" not in msg and str(path) in msg
    return msg


def test_bad_files_give_one_line_errors_naming_the_file(tmp_path):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    assert "empty file" in one_line_error(empty)

    text = tmp_path / "notes.mcap"
    text.write_text("these are not the bytes you are looking for\n")
    assert "not an MCAP file" in one_line_error(text)

    assert "cannot open" in one_line_error(tmp_path / "missing.mcap")

    good = tmp_path / "run.mcap"
    write(good, [(0.0, 300, "end"), (4.0, 300, "end")])
    data = good.read_bytes()
    for cut in (5, 100, len(data) // 2, len(data) - 10):
        cut_path = tmp_path / f"cut{cut}.mcap"
        cut_path.write_bytes(data[:cut])
        assert "truncated" in one_line_error(cut_path) and "collect repair" in one_line_error(cut_path)

    foreign = tmp_path / "foreign.mcap"
    with open(foreign, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("other.Thing", "jsonschema", b"{}")
        cid = w.register_channel("/camera", "json", sid)
        w.add_message(cid, log_time=1, data=b"{}", publish_time=1)
        w.finish()
    assert "not an lfd-panda recording" in one_line_error(foreign)
    assert "/camera" in one_line_error(foreign)


def test_malformed_messages_and_inconsistent_events_are_errors(tmp_path):
    bad = tmp_path / "bad.mcap"
    with RecordingWriter(bad, RunMetadata(**RUN)) as w:
        w.start_episode(0, 0.0)
        w.write("/panda/state", "lfd.RobotState", b'{"seq": 1}', 0.0)
        w.end_episode(0.0)
    assert "malformed message on /panda/state" in one_line_error(bad)

    orphan = tmp_path / "orphan.mcap"
    with RecordingWriter(orphan, RunMetadata(**RUN)) as w:
        w.write("/episodes", "lfd.EpisodeEvent", EpisodeEvent(t=1.0, episode=4, event="end"), 1.0)
    assert "'end' of episode 4" in one_line_error(orphan)


def test_scan_reads_a_file_still_being_written(tmp_path):
    """A reader must not need the footer: a second process can inspect a live file."""
    path = tmp_path / "live.mcap"
    w = RecordingWriter(path, RunMetadata(**RUN), flush_every_s=0.0)
    w.start_episode(0, 0.0)
    w.write("/panda/state", "lfd.RobotState", state(0.0, 0.5), 0.0)
    code = ("import sys; from collect.reader import scan_file; s = scan_file(sys.argv[1]); "
            "print(s.complete, len(s.messages))")
    out = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, check=True)
    w.close()
    assert out.stdout.split() == ["False", "2"]
    assert scan_file(path).complete


@pytest.mark.parametrize("field, value, words", [
    ("frame_origin", "[" * 50000 + "]" * 50000, "run metadata is malformed"),
    ("frame_axes", "[1, 2]", "run metadata is malformed"),
    ("target", '"0.1"', "run metadata"),
    ("rate", "1" + "0" * 5000, "non-finite or non-numeric value"),
])
def test_hostile_run_metadata_is_a_one_line_error(tmp_path, field, value, words):
    path = tmp_path / "meta.mcap"
    write(path, [(0.0, 5, "end")])
    s = scan_file(path)
    for m in s.metadata:                     # rewrite the file with one run-metadata field replaced
        if m.name == "lfd.run":
            m.metadata[field] = value
    bad = tmp_path / "bad.mcap"
    with open(bad, "wb") as f:
        w = Writer(f)
        w.start()
        for m in s.metadata:
            w.add_metadata(m.name, dict(m.metadata))
        sid = {k: w.register_schema(v.name, v.encoding, v.data) for k, v in s.schemas.items()}
        cid = {k: w.register_channel(c.topic, c.message_encoding, sid[c.schema_id]) for k, c in s.channels.items()}
        for m in s.messages:
            w.add_message(cid[m.channel_id], log_time=m.log_time, data=m.data, publish_time=m.publish_time)
        w.finish()
    msg = one_line_error(bad)
    assert words in msg and str(bad) in msg
