"""collect repair: a recording cut at any byte is salvaged into a valid file that says what was lost."""

import numpy as np
import pytest

from collect.mcap_io import RecordingError
from collect.reader import read_recording, scan_file
from collect.record import record
from collect.repair import CLOSE_NOTE, repair
from sim.bus.messages import EpisodeEvent
from test_schemas_foxglove import validate_recording


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("repair") / "run.mcap"
    record("reach", 3, out, seed=2, progress=False)
    return out


def test_a_file_cut_at_arbitrary_bytes_is_salvaged(recording, tmp_path):
    data = recording.read_bytes()
    original = read_recording(recording)
    orig_scan = scan_file(recording)
    orig_schemas = {c.topic: orig_scan.schemas[c.schema_id].data for c in orig_scan.channels.values()}
    rng = np.random.default_rng(0)
    cuts = sorted(set(rng.integers(40, len(data) - 1, 6).tolist()) | {len(data) // 2, len(data) - 1})
    for cut in cuts:
        cut_path, fixed = tmp_path / f"cut{cut}.mcap", tmp_path / f"fixed{cut}.mcap"
        cut_path.write_bytes(data[:cut])
        report = repair(cut_path, fixed)
        assert not report.was_complete and report.problem and report.bytes_total == cut
        assert report.bytes_kept <= cut
        if cut == cuts[-1]:
            validate_recording(fixed)                 # every kept message valid (the others: same bytes)
        kept = scan_file(fixed)
        assert all(kept.schemas[c.schema_id].data == orig_schemas[c.topic] for c in kept.channels.values())
        # what is kept is an exact prefix of the original messages; the one message added is the abort
        # that closes the episode the cut left open
        added = kept.messages[report.messages_kept:]
        assert kept.complete and len(added) == (report.closed is not None)
        orig = orig_scan.messages
        n = report.messages_kept
        assert [m.data for m in kept.messages[:n]] == [m.data for m in orig[:n]]
        for m in added:
            ev = EpisodeEvent.decode(m.data)
            assert kept.topic_of(m) == "/episodes" and ev.event == "abort" and ev.note == CLOSE_NOTE
            assert (ev.episode, ev.t) == report.closed
        if report.ours:
            rec = read_recording(fixed)
            assert [e.index for e in rec.complete_episodes] == report.episodes_complete
            assert report.episodes_complete == list(range(len(report.episodes_complete)))
            for e in rec.complete_episodes:          # complete episodes survive bit for bit
                np.testing.assert_array_equal(e.ee_position, original.episodes[e.index].ee_position)
            assert set(report.episodes_incomplete).isdisjoint(report.episodes_complete)
        summary = report.summary()
        assert "lost the last" in summary and "last good time" in summary


def test_a_cut_late_in_the_file_keeps_the_earlier_episodes(recording, tmp_path):
    data = recording.read_bytes()
    cut_path, fixed = tmp_path / "late.mcap", tmp_path / "late_fixed.mcap"
    cut_path.write_bytes(data[: int(len(data) * 0.9)])
    report = repair(cut_path, fixed)
    assert report.ours and len(report.episodes_complete) >= 2
    assert report.last_good_time is not None and report.last_good_time > 1.0
    assert "episodes: " in report.summary()


def test_a_complete_file_is_rewritten_without_loss(recording, tmp_path):
    report = repair(recording, tmp_path / "same.mcap")
    assert report.was_complete and report.episodes_complete == [0, 1, 2] and not report.episodes_incomplete
    assert report.messages_kept == len(scan_file(recording).messages)
    assert "nothing lost" in report.summary()


def test_unusable_inputs_are_one_line_errors(recording, tmp_path):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(RecordingError, match="empty file"):
        repair(empty, tmp_path / "o.mcap")
    text = tmp_path / "t.mcap"
    text.write_text("hello")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        repair(text, tmp_path / "o.mcap")
    with pytest.raises(RecordingError, match="must differ"):
        repair(recording, recording)
