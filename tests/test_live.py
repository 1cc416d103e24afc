"""collect.live: a live zenoh recording of a running robot and a teleoperated recording, both
validated like every recording (each message against its channel's schema, Foxglove's own too)
and read back as demonstrations."""

import json
import os
import queue
import subprocess
import sys
import threading
import time

import zenoh

from collect.export import read_recording_demos
from collect.live import record_from_zenoh
from collect.reader import read_recording
from collect.teleop import record_teleop
from sim.bus.messages import EpisodeEvent, Keys, MessageError, RobotState, VelocityCommand
from sim.bus.transport import ZenohOptions, free_port, open_session
from test_schemas_foxglove import validate_recording


class _Answer:
    """Answers each state with a constant velocity (worker thread; the callback only queues)."""

    def __init__(self, session, keys, velocity):
        self.inbox, self.keys, self.v = queue.SimpleQueue(), keys, velocity
        self.pub = session.declare_publisher(keys.cmd_ee_velocity)
        self.sub = session.declare_subscriber(keys.state, lambda s: self.inbox.put(s.payload.to_bytes()))
        self.seen = 0
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while (p := self.inbox.get()) is not None:
            try:
                s = RobotState.decode(p)
            except MessageError:
                continue
            self.seen += 1
            self.pub.put(VelocityCommand(t=s.t, seq=s.seq, linear=self.v, source="test").encode())

    def close(self):
        self.inbox.put(None)
        self.thread.join(5)
        self.sub.undeclare()
        self.pub.undeclare()


def test_record_from_zenoh_a_running_robot(tmp_path):
    keys, port = Keys("ltest"), free_port()
    pushes = tmp_path / "push.json"
    pushes.write_text(json.dumps([{"t0": 0.3, "duration": 0.2, "force": [0, 15, 0], "label": "nudge"}]))
    out = tmp_path / "live.mcap"
    result, done = {}, threading.Event()
    recorder = threading.Thread(target=lambda: result.update(s=record_from_zenoh(
        f"{keys.robot}/**", out, None, ZenohOptions(listen=[f"tcp/127.0.0.1:{port}"]), stop=done)))
    recorder.start()
    sim = subprocess.Popen([sys.executable, "-m", "sim.cli", "run", "--robot", keys.robot, "--duration", "1.2",
                            "--pushes", str(pushes), "--connect", f"tcp/127.0.0.1:{port}"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        with open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"])) as s:
            answer = _Answer(s, keys, [0.0, 0.0, 0.04])
            for _ in range(3000):
                if answer.seen:
                    break
                time.sleep(0.01)
            sim.communicate(timeout=60)
            time.sleep(0.2)
            done.set()                                # the robot is done: finalise the recording
            answer.close()
        recorder.join(30)
    finally:
        if sim.poll() is None:
            sim.kill()
    summary = result["s"]
    counts = validate_recording(out)                    # every message against its channel's schema
    assert summary.states > 800 and counts["/ltest/state"] == summary.states
    assert "/ltest/state/sampled" not in counts and not summary.skipped.get("other keys"), summary   # copies
    for t in ("/ltest/joint_states", "/ltest/ee_pose", "/ltest/ee_twist"):
        assert counts[t] == summary.states              # derived for Foxglove's panels
    assert counts["/ltest/cmd/ee_velocity"] > 500 and counts["/ltest/wrench/external"] > 10
    rec = read_recording(out)
    assert rec.run.source == "zenoh" and rec.run.robot == "ltest"
    assert len(rec.complete_episodes) == 1
    ep = rec.complete_episodes[0]
    assert ep.ee_position[-1, 2] - ep.ee_position[0, 2] > 0.01      # it followed the +z command
    assert "nudge" in rec.wrenches.of_source("push").label
    demos = read_recording_demos(out)                   # what `learn fit live.mcap` reads
    assert len(demos) == 1 and demos.x[0].shape[1] == 3


def _recording(keyexpr: str, out, seconds: float) -> tuple[threading.Thread, dict, int]:
    """A recorder of ``keyexpr`` running for ``seconds`` in a thread (its summary lands in the dict)."""
    port, result = free_port(), {}
    rec = threading.Thread(target=lambda: result.update(s=record_from_zenoh(
        keyexpr, out, seconds, ZenohOptions(listen=[f"tcp/127.0.0.1:{port}"]))))
    rec.start()
    time.sleep(0.5)
    return rec, result, port


def test_malformed_messages_and_other_keys_are_counted_and_skipped(tmp_path):
    out = tmp_path / "junk.mcap"
    rec, result, port = _recording("junk/**", out, 1.5)
    with open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"])) as s:
        time.sleep(0.3)
        block = zenoh.CongestionControl.BLOCK
        for payload in (b"{not json", b"[]", b'{"seq": 1}'):
            s.put("junk/state", payload, congestion_control=block)
        s.put("junk/cmd/ee_velocity", b"{}", congestion_control=block)
        s.put("junk/something/else", b"42", congestion_control=block)
        rec.join(30)
    summary = result["s"]
    assert summary.skipped == {"other keys": 1, "malformed": 4} and summary.states == 0
    validate_recording(out)                              # still a valid (empty) recording


def test_record_teleop_episodes_start_and_end_on_zenoh_events(tmp_path):
    keys, port = Keys("teleop"), free_port()
    out = tmp_path / "teleop.mcap"
    result = {}
    rec = threading.Thread(target=lambda: result.update(s=record_teleop(
        out, 2, 100.0, 0, False, ZenohOptions(listen=[f"tcp/127.0.0.1:{port}"]), robot=keys.robot)))
    rec.start()
    with open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"])) as s:
        states = queue.SimpleQueue()
        sub = s.declare_subscriber(keys.state, lambda smp: states.put(1))
        states.get(timeout=60)                          # the robot is up
        cmd = s.declare_publisher(keys.cmd_ee_velocity)

        def demo(i, v):
            s.put(keys.episode, EpisodeEvent(t=0.0, episode=i, event="start", task="teleop").encode())
            t_end = time.monotonic() + 0.5
            while time.monotonic() < t_end:             # a joystick at ~200 Hz
                cmd.put(VelocityCommand(t=0.0, seq=0, linear=v, source="joystick").encode())
                time.sleep(0.005)
            s.put(keys.episode, EpisodeEvent(t=0.0, episode=i, event="end").encode())
            time.sleep(0.2)

        demo(0, [0.05, 0.0, 0.0])
        demo(1, [0.0, -0.05, 0.0])
        rec.join(30)
        sub.undeclare()
        cmd.undeclare()
    assert not rec.is_alive()
    assert result["s"].episodes_complete == 2
    validate_recording(out)
    demos = read_recording_demos(out)
    assert len(demos) == 2
    dx = [x[-1] - x[0] for x in demos.x]
    assert dx[0][0] > 0.01 and abs(dx[0][1]) < 0.005     # episode 0 went +x
    assert dx[1][1] < -0.01 and abs(dx[1][0]) < 0.005    # episode 1 went -y


def test_hostile_payloads_never_stop_the_recorder(tmp_path):
    from bench.hostile import payloads

    out = tmp_path / "hostile.mcap"
    rec, result, port = _recording("hz/**", out, 4.0)
    corpus = payloads(VelocityCommand(t=0.0, seq=0, linear=[0.0, 0.0, 0.0]).to_json())
    with open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"])) as s:
        time.sleep(0.3)
        for key in ("hz/state", "hz/cmd/ee_velocity", "hz/episode", "hz/wrench/external"):
            for _, payload in corpus[:60]:
                s.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
        rec.join(30)
    assert not rec.is_alive()
    summary = result["s"]
    assert sum(summary.skipped.values()) >= 4 * 60 - 20
    validate_recording(out)                              # only valid messages were written


def test_a_killed_live_recording_is_repaired_and_learnable_when_asked(tmp_path):
    keys, port = Keys("ktest"), free_port()
    out, fixed = tmp_path / "killed.mcap", tmp_path / "fixed.mcap"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    recorder = subprocess.Popen([sys.executable, "-m", "collect.cli", "record", "--from-zenoh", f"{keys.robot}/**",
                                 "-o", str(out), "--listen", f"tcp/127.0.0.1:{port}"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    sim = subprocess.Popen([sys.executable, "-m", "sim.cli", "run", "--robot", keys.robot, "--duration", "30",
                            "--connect", f"tcp/127.0.0.1:{port}"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        with open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"])) as s:
            answer = _Answer(s, keys, [0.03, 0.0, 0.0])
            t_end = time.monotonic() + 60
            while answer.seen < 2500 and time.monotonic() < t_end:
                time.sleep(0.05)
            time.sleep(1.2)                              # at least one flush after the motion
            recorder.kill()                             # SIGKILL: no chance to finalise
            recorder.communicate(timeout=30)
            answer.close()
    finally:
        for p in (recorder, sim):
            if p.poll() is None:
                p.kill()
                p.communicate(timeout=30)
    cli = [sys.executable, "-m", "collect.cli"]
    r = subprocess.run(cli + ["repair", str(out), "-o", str(fixed)], capture_output=True, text=True, env=env)
    assert r.returncode == 0 and "marked aborted" in r.stdout, r.stdout + r.stderr
    r = subprocess.run(cli + ["export", str(fixed), "-o", str(tmp_path / "d.npz")], capture_output=True,
                       text=True, env=env)
    assert r.returncode == 2 and "--include-aborted" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run(cli + ["export", str(fixed), "-o", str(tmp_path / "d.npz"), "--include-aborted"],
                       capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    demos = read_recording_demos(fixed, include_aborted=True)
    assert len(demos) == 1 and len(demos.t[0]) > 1500
    assert demos.x[0][-1, 0] - demos.x[0][0, 0] > 0.02            # the +x motion is there
    r = subprocess.run([sys.executable, "-m", "learn.cli", "fit", str(fixed), "-o", str(tmp_path / "m.lfd"),
                        "--include-aborted", "--iterations", "20", "--no-plot", "-q"],
                       capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0 and (tmp_path / "m.lfd").exists(), r.stderr


def test_a_full_disk_names_the_recording():
    from collect.mcap_io import RecordingError, RecordingWriter, RunMetadata

    run = RunMetadata(task="t", kind="discrete", frame_origin=[0.0] * 3, frame_axes=[[1.0, 0, 0], [0, 1.0, 0]],
                      plane="xy", target=[0.0, 0.0], rate=100.0, seed=0)
    try:
        RecordingWriter("/dev/full", run)
    except RecordingError as e:
        assert str(e).startswith("/dev/full: cannot write (No space left on device)")
    else:
        raise AssertionError("writing to a full device must fail")
