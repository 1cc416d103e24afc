"""collect.record: real PyBullet (DIRECT) recordings, validated message by message."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from collect.mcap_io import RecordingError
from collect.reader import read_recording, scan_file
from collect.record import record
from sim.world.pushes import load as load_pushes
from sim.world.tasks import get_task
from test_schemas_foxglove import validate_recording

PUSH = {"t0": 0.6, "duration": 0.3, "force": [0.0, 30.0, 2.0], "label": "left"}


@pytest.fixture(scope="module")
def pushed(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    schedule = d / "pushes.json"
    schedule.write_text(json.dumps([PUSH]))
    out = d / "run.mcap"
    summary = record("reach", 2, out, seed=4, rate=100.0, pushes=str(schedule), progress=False)
    return summary, out, schedule


def test_recording_is_valid_message_by_message_and_has_every_channel(pushed):
    summary, out, _ = pushed
    counts = validate_recording(out)
    assert summary.episodes_complete == 2 and not summary.interrupted and summary.size_bytes == out.stat().st_size
    n = counts["/panda/state"]
    for name in ("/panda/joint_states", "/panda/ee_pose", "/panda/ee_twist"):
        assert counts[name] == n
    assert counts["/tf"] == pytest.approx(n / 4, abs=3)          # 25 Hz next to 100 Hz samples
    assert counts["/episodes"] == 4 and counts["/log"] >= 2
    assert counts["/panda/wrench/external"] > n                 # the hand every sample, plus the push


def test_what_is_recorded_is_the_arms_motion_at_the_rate_with_the_hands_force(pushed):
    _, out, _ = pushed
    rec = read_recording(out)
    task = get_task("reach")
    assert rec.run.task == "reach" and rec.run.kind == "discrete" and rec.run.rate == 100.0
    assert rec.run.extra["control_rate_hz"] == 250.0 and rec.run.extra["physics_rate_hz"] == 1000.0
    for e in rec.episodes:
        assert e.complete and e.meta is not None and e.meta.samples == e.t.size
        np.testing.assert_allclose(np.diff(e.t), 0.01, atol=1e-6)
        # the episode is the arm moving from its start to rest on the target
        assert np.linalg.norm(e.ee_position[-1] - task.target) < 0.005
        assert np.linalg.norm(e.ee_position[0] - e.ee_position[-1]) > 0.1
        assert np.linalg.norm(e.ee_velocity[-1]) < 0.02
        # velocity is consistent with the positions (what the arm did, not the hand's reference)
        v_fd = np.gradient(e.ee_position, e.t, axis=0)
        assert np.median(np.linalg.norm(v_fd - e.ee_velocity, axis=1)) < 0.01
        hand = e.wrenches.of_source("teacher")
        assert hand.t.size == e.t.size and np.max(np.linalg.norm(hand.force, axis=1)) > 1.0
        assert e.q.shape == (e.t.size, 7) and len(e.joint_names) == 7


def test_pushes_appear_with_their_profile_and_label(pushed):
    _, out, schedule = pushed
    rec = read_recording(out)
    push = load_pushes(schedule).pushes[0]
    got = rec.wrenches.of_source("push")
    assert set(got.label) == {"left"}
    expected = np.array([push.force_at(t) for t in got.t])
    np.testing.assert_allclose(got.force, expected, atol=1e-9)
    assert got.t.min() <= push.t0 + 0.01 and got.t.max() >= push.t1           # rises from and returns to zero
    assert np.linalg.norm(got.force, axis=1).max() > 0.95 * np.linalg.norm(PUSH["force"])
    assert np.allclose(got.force[-1], 0.0)
    assert rec.run.extra["pushes"]["schedule"][0]["label"] == "left"


def test_same_seed_same_demos(tmp_path):
    a = record("reach", 1, tmp_path / "a.mcap", seed=9, progress=False)
    b = record("reach", 1, tmp_path / "b.mcap", seed=9, progress=False)
    ea, eb = read_recording(a.path).episodes[0], read_recording(b.path).episodes[0]
    np.testing.assert_array_equal(ea.ee_position, eb.ee_position)


def test_bad_settings_are_refused_before_anything_is_written(tmp_path):
    out = tmp_path / "x.mcap"
    with pytest.raises(RecordingError, match="does not divide"):
        record("reach", 1, out, rate=300.0, progress=False)
    with pytest.raises(RecordingError, match="at least 1"):
        record("reach", 0, out, progress=False)
    with pytest.raises(ValueError, match="unknown task 'dance'"):
        record("dance", 1, out, progress=False)
    assert not out.exists()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "Ctrl-C"])
def test_a_stop_signal_finalises_a_valid_file_with_the_finished_episodes(tmp_path, sig):
    out = tmp_path / "term.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "collect.cli", "record", "--task", "reach", "--demos", "50",
                             "-o", str(out), "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:           # wait for one finished episode on disk
            time.sleep(0.2)
            if out.exists() and out.stat().st_size > 0:
                try:
                    done = [m for m in scan_file(out).metadata if m.name == "lfd.episode"]
                except RecordingError:
                    continue
                if done:
                    break
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr and "interrupted" in stdout
    validate_recording(out)
    rec = read_recording(out)
    statuses = [e.status for e in rec.episodes]
    # the episode running at the signal is closed with 'abort' (none, if it came between two episodes)
    assert statuses.count("complete") >= 1 and statuses[-1] in ("complete", "aborted")
    assert all(s == "complete" for s in statuses[:-1])
    assert len(statuses) < 50 and statuses.count("complete") == len(rec.complete_episodes)
