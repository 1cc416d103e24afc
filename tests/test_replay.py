"""``collect replay``: an episode's recorded commands sent again through the robot's command path, and the
replayed end-effector path compared with the recorded one — on a lockstep robot of its own (deterministic),
on a running ``sim run`` (attached: driven to the start first), and recorded when asked."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from collect.mcap_io import RecordingError
from collect.reader import read_recording
from collect.replay import path_distances, replay
from recordings import teleop_recording
from test_schemas_foxglove import validate_recording


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    from collect.record import record

    tmp = tmp_path_factory.mktemp("replay")
    tel, kin = tmp / "teleop.mcap", tmp / "kinesthetic.mcap"
    teleop_recording(tel, "rp")
    record("reach", 2, kin, seed=3, progress=False)
    return tel, kin


def test_path_distances_are_zero_for_the_same_path_and_the_offset_for_a_shifted_one():
    t = np.linspace(0, 1, 101)
    x = np.column_stack([t, np.sin(t), 0 * t])
    a, p = path_distances(t, x, t, x)
    assert a.max() < 1e-12 and p.max() < 1e-12
    a, p = path_distances(t, x, t, x + [0.0, 0.0, 0.003])
    np.testing.assert_allclose(a, 0.003, atol=1e-12)
    np.testing.assert_allclose(p, 0.003, atol=1e-9)


def test_replaying_teleop_commands_retraces_the_recorded_path(recordings, tmp_path):
    tel, _ = recordings
    out = tmp_path / "replayed.mcap"
    s = replay(tel, episode=1, record=out)
    assert s.source == "commands" and s.commands > 20 and s.above_limit == 0
    # the commands the robot followed when recorded, followed again: the same path, within what the live
    # recorder's stamps allow. It stamps a command with the newest state it sampled (100 Hz), so the start
    # and the stop of a motion may be off by ~10 ms, up to ~50 ms on a busy machine: at 6 cm/s, 3 mm each
    ep = [e for e in read_recording(tel).episodes if e.index == 1][0]
    assert float(np.linalg.norm(ep.ee_position[-1] - ep.ee_position[0])) > 0.02      # it did move
    assert s.mean_m < 0.005 and s.max_m < 0.008 and s.path_max_m < 0.008 and s.final_m < 0.008, s.describe()
    again = replay(tel, episode=1)
    assert abs(again.mean_m - s.mean_m) < 2e-4        # lockstep: the same on a busy machine
    validate_recording(out)
    rec = read_recording(out)
    assert [e.status for e in rec.episodes] == ["complete"]
    # what went to the robot is what was recorded: every replayed twist is one of the episode's commands
    from mcap.reader import make_reader
    import json

    def twists(path, t0=-1.0, t1=1e18):
        with open(path, "rb") as f:
            return {tuple(round(c[p][k], 9) for p in ("linear", "angular") for k in "xyz")
                    for _, _, m in make_reader(f).iter_messages(topics=["/rp/cmd/ee_velocity"])
                    if t0 <= m.log_time * 1e-9 <= t1 for c in [json.loads(m.data)]}
    sent = twists(out) - {(0.0,) * 6}
    assert sent and sent <= twists(tel, ep.t[0], ep.t[-1])
    assert "mean" in s.describe() and "max" in s.describe()


def test_a_kinesthetic_episode_replays_its_measured_twist_and_says_when_the_limit_bounds_it(recordings):
    _, kin = recordings
    fast = replay(kin, episode=0, speed=1.0)
    slow = replay(kin, episode=0, speed=0.5)
    assert fast.source == slow.source == "measured twist"
    assert fast.above_limit > 0 and "above the robot's 0.25 m/s limit" in fast.describe()
    assert slow.above_limit == 0
    assert slow.max_m < 0.002 and slow.final_m < 0.002, slow.describe()     # within the limits: retraced
    assert fast.max_m > slow.max_m                                           # bounded: it lags


def test_replay_on_a_running_robot_drives_it_to_the_start_first(recordings, tmp_path):
    from sim.bus.transport import ZenohOptions, free_port

    tel, _ = recordings
    port = free_port()
    sim = subprocess.Popen([sys.executable, "-m", "sim.cli", "run", "--robot", "rp", "--listen",
                            f"tcp/127.0.0.1:{port}", "--start", "0.45,0.1,0.35"],
                           stderr=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    try:
        s = replay(tel, episode=0, attach=True, zenoh_options=ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"]))
    finally:
        sim.terminate()
        sim.wait(20)
    assert s.source == "commands"
    # driven from 10+ cm away to the episode's start, then the commands: the path's shape within millimetres.
    # (In real time on a shared machine a late command makes the robot hold a tick or so: time-aligned and
    # final distances depend on the machine's load, so they are printed, not bounded here.)
    assert s.start_m < 0.004 and s.path_max_m < 0.005, s.describe()


def test_bad_replays_are_one_line_errors(recordings, tmp_path):
    tel, _ = recordings
    with pytest.raises(RecordingError, match="no episode 9"):
        replay(tel, episode=9)
    with pytest.raises(RecordingError, match="--speed must be in"):
        replay(tel, speed=0.0)
    r = subprocess.run([sys.executable, "-m", "collect.cli", "replay", str(tel), "--episode", "9"],
                       capture_output=True, text=True, timeout=120)
    lines = [x for x in r.stderr.splitlines() if x.strip() and "pybullet build" not in x]
    assert r.returncode == 2 and len(lines) == 1 and "no episode 9 (episodes: [0, 1, 2])" in lines[0]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(tel.read_bytes()[:4000])
    with pytest.raises(RecordingError, match="truncated or corrupt"):
        replay(cut)
