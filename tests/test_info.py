"""collect info: episodes, durations, rates, gaps, topics, kinds and run metadata of a real recording."""

import json

import numpy as np
import pytest
from mcap.writer import Writer

from collect.info import format_info, info
from collect.mcap_io import RecordingError
from collect.reader import read_recording
from collect.record import record


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("info") / "run.mcap"
    record("reach", 2, out, seed=1, pushes="rough", progress=False)
    return out


def test_info_reports_what_the_file_holds(recording):
    d = info(recording)
    rec = read_recording(recording)
    json.dumps(d)                                            # serialisable (collect info --json)
    assert d["run"]["task"] == "reach" and d["run"]["seed"] == 1 and d["size_bytes"] == recording.stat().st_size
    ep = d["episodes"]
    assert ep["count"] == 2 and ep["complete"] == 2 and ep["aborted"] == ep["incomplete"] == 0
    assert [e["duration_s"] for e in ep["list"]] == pytest.approx([e.duration for e in rec.episodes])
    assert ep["duration_s"]["max"] == pytest.approx(max(e.duration for e in rec.episodes))
    topics = d["topics"]
    assert topics["/panda/state"]["schema"] == "lfd.RobotState"
    assert topics["/panda/state"]["rate_hz"] == pytest.approx(100.0, rel=1e-3)
    assert topics["/tf"]["rate_hz"] == pytest.approx(25.0, rel=1e-3)
    assert topics["/panda/joint_states"]["schema"] == "foxglove.JointStates"
    assert topics["/panda/state"]["count"] == sum(e.t.size for e in rec.episodes)
    # the largest gap of the samples is the pause between the two episodes, and info says where
    gap = topics["/panda/state"]["max_gap_s"]
    assert gap == pytest.approx(rec.episodes[1].t[0] - rec.episodes[0].t[-1], abs=1e-6)
    assert topics["/panda/state"]["max_gap_at_s"] == pytest.approx(rec.episodes[0].t[-1], abs=1e-6)
    assert d["kinds"]["task"] == "discrete" and d["kinds"]["wrench_sources"]["teacher"] == topics["/panda/state"]["count"]
    assert d["kinds"]["push_labels"] and all(lab.startswith("rough") for lab in d["kinds"]["push_labels"])
    planned = {p["label"]: p for p in rec.run.extra["pushes"]["schedule"]}
    for p in d["pushes"]:                                   # the recorded profile matches the plan
        plan = planned[p["label"]]
        assert plan["t0"] <= p["t_start_s"] and p["t_end_s"] <= plan["t0"] + plan["duration"] + 0.011
        assert 0.8 * np.linalg.norm(plan["force"]) <= p["peak_n"] <= np.linalg.norm(plan["force"]) + 1e-9


def test_printed_summary_names_episodes_topics_and_rates(recording):
    text = format_info(info(recording))
    assert "episodes  2: 2 complete" in text
    assert "/panda/state" in text and "lfd.RobotState" in text and "100.0" in text
    assert "reach (discrete, kinesthetic)" in text and "pushes: rough" in text


def test_bad_files_are_one_line_errors_naming_them(recording, tmp_path):
    data = recording.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 3])
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"PK\x03\x04 not an mcap")
    foreign = tmp_path / "foreign.mcap"
    with open(foreign, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("other", {"a": "b"})
        w.finish()
    for path, what in ((cut, "truncated"), (empty, "empty"), (junk, "not an MCAP"), (foreign, "not an lfd-panda")):
        with pytest.raises(RecordingError) as e:
            info(path)
        assert str(path) in str(e.value) and what in str(e.value) and "\n" not in str(e.value)
