"""sim.node (`sim run`): the robot as a separate zenoh process; the test is the commander."""

import json
import os
import queue
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh

from sim.bus.messages import KEYBOARD_SOURCE, Keys, RobotState, VelocityCommand, WrenchStamped
from sim.bus.transport import ZenohOptions, free_port, is_loopback, listening_addresses, open_session
from sim.ticklog import read_tick_log

ROBOT = "ntest"
KEYS = Keys(ROBOT)


def _sim(args, port, tick_log):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "sim.cli", "run", "--robot", ROBOT, "--tick-log", str(tick_log),
                             "--listen", f"tcp/127.0.0.1:{port}", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def _finish(p, timeout=60):
    try:
        out, err = p.communicate(timeout=timeout)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    return json.loads(err.strip().splitlines()[-1])       # the run's summary line


class Commander:
    """Answers every state (in a worker thread, never in the callback) with ``velocity(state)``."""

    def __init__(self, session, velocity, source="test-commander"):
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.velocity, self.source = velocity, source
        self.pub = session.declare_publisher(KEYS.cmd_ee_velocity)
        self.sub = session.declare_subscriber(KEYS.state, lambda s: self.inbox.put(s.payload.to_bytes()))
        self.states: list[RobotState] = []
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while True:
            p = self.inbox.get()
            if p is None:
                return
            s = RobotState.decode(p)
            self.states.append(s)
            v = self.velocity(s)
            if v is not None:
                self.pub.put(VelocityCommand(t=s.t, seq=s.seq, linear=list(v), source=self.source).encode())

    def close(self):
        self.inbox.put(None)
        self.thread.join(5)
        self.sub.undeclare()
        self.pub.undeclare()


def _wait_for(pred, timeout=30.0):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(0.01)
    return False


def test_stale_commands_make_the_arm_hold_still_and_malformed_floods_do_not_stop_it(tmp_path):
    """Real time: commands stop -> hold at the first tick past the deadline; garbage is dropped."""
    port, log = free_port(), tmp_path / "ticks.npz"
    p = _sim(["--duration", "1.5", "--deadline", "0.05"], port, log)
    with open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"])) as s:
        # moves +x until state 700 (0.7 s), then goes silent (e.g. the policy died)
        cmd = Commander(s, lambda st: [0.05, 0.0, 0.0] if st.seq < 700 else None)
        flood = s.declare_publisher(KEYS.cmd_ee_velocity, congestion_control=zenoh.CongestionControl.BLOCK)
        assert _wait_for(lambda: len(cmd.states) > 50)
        for i in range(2000):                         # a flood of malformed commands while it moves
            flood.put([b"{", b"null", b'{"seq": 1, "timestamp": {"sec": 0, "nsec": 0}, "linear": {"x": "NaN"}}',
                       b"\x00" * 300][i % 4])
        stats = _finish(p)
        cmd.close()
        flood.undeclare()
    dropped = stats["dropped"]          # every message of the flood refused and counted
    assert stats["ticks"] == 1500 and dropped["malformed"] + dropped.get("overflow", 0) >= 2000, stats
    d = read_tick_log(log)
    hold, age, vcmd, pos = d["hold"], d["cmd_age"], d["velocity_cmd"], d["position"]
    moving = np.flatnonzero(~hold)
    assert moving.size > 100 and moving[-1] >= 700
    last = moving[-1]
    assert age[last] <= 0.05 < age[last + 1]          # hold starts at the first tick past the deadline
    assert np.all(hold[last + 1:]) and np.allclose(vcmd[last + 1:], 0.0)
    assert pos[last, 0] - pos[moving[0], 0] > 0.01     # it did follow the +x command
    # it stops: over the remaining ~1 s it stays within 5 mm (at the commanded 5 cm/s it would go 5 cm)
    assert np.abs(pos[last:] - pos[last]).max() < 5e-3


def test_a_teleop_stream_that_stalls_mid_press_is_told_once_per_press(tmp_path):
    """A loaded machine stalls a keyboard's stream several times while a key is held: each stall holds the
    arm, but the terminal gets one line per press (the issue: one per stall filled the teleop screen);
    a release (a stop command, then silence) holds without a line and lets the next press's stall be told."""
    stalls = [(300, 400), (600, 700), (900, 1000), (1800, 1900), (2100, 2200)]    # states left unanswered

    def keyboard(st):
        if any(a <= st.seq < b for a, b in stalls) or 1400 <= st.seq < 1600 or st.seq >= 2500:
            return None                                  # stalls; the release's silence; the end
        if 1300 <= st.seq < 1400:
            return [0.0, 0.0, 0.0]                       # the key released: a stop, then silence
        return [0.0, 0.02 if st.seq < 1300 else -0.02, 0.0]

    port = free_port()
    p = _sim(["--duration", "3.0", "--deadline", "0.05"], port, tmp_path / "ticks.npz")
    with open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"])) as s:
        cmd = Commander(s, keyboard, source=KEYBOARD_SOURCE)
        try:
            _, err = p.communicate(timeout=60)
        finally:
            if p.poll() is None:
                p.kill()
        cmd.close()
    assert p.returncode == 0, err
    stats = json.loads(err.strip().splitlines()[-1])
    assert stats["holds"] >= 7, stats                    # five stalls, the release, the end: each held the arm
    told = [line for line in err.splitlines() if "holding still" in line]
    assert len(told) == 2, "\n".join(told)              # one per press


def _lockstep_run(tmp_path, name, pushes):
    port, log = free_port(), tmp_path / f"{name}.npz"
    p = _sim(["--lockstep", "--duration", "0.6", "--pushes", str(pushes), "--start", "0.45,0.05,0.3"], port, log)
    wrenches, alive, states, sampled = [], [], {}, []
    try:
        with open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"])) as s:
            lv = s.liveliness().declare_subscriber(KEYS.alive, lambda smp: alive.append(str(smp.kind)),
                                                   history=True)
            ws = s.declare_subscriber(KEYS.wrench_external, lambda smp: wrenches.append(smp.payload.to_bytes()))
            ss = s.declare_subscriber(KEYS.state, lambda smp: states.setdefault(
                RobotState.decode(smp.payload.to_bytes()).seq, smp.payload.to_bytes()))
            sv = s.declare_subscriber(KEYS.state_sampled, lambda smp: sampled.append(smp.payload.to_bytes()))
            target = np.array([0.5, 0.0, 0.3])
            cmd = Commander(s, lambda st: 2.0 * (target - np.asarray(st.ee_position)))
            assert _wait_for(lambda: len(cmd.states) > 10)
            listening = listening_addresses(p.pid)
            stats = _finish(p)
            cmd.close()
            _wait_for(lambda: len(alive) >= 2, 5.0)
            for d in (ws, lv, ss, sv):
                d.undeclare()
    finally:
        if p.poll() is None:
            p.kill()
    # the sampled key: every 20th state, the very bytes sent on the state key
    assert [RobotState.decode(b).seq for b in sampled] == list(range(0, 600, 20))
    assert all(states[RobotState.decode(b).seq] == b for b in sampled)
    return stats, read_tick_log(log), [WrenchStamped.decode(w) for w in wrenches], alive, listening


def test_lockstep_is_deterministic_publishes_pushes_sampled_states_liveliness_and_listens_on_loopback_only(tmp_path):
    pushes = tmp_path / "one_push.json"
    pushes.write_text(json.dumps([{"t0": 0.1, "duration": 0.2, "force": [0.0, 20.0, 0.0], "label": "poke"}]))
    a_stats, a, a_wrench, alive, listening = _lockstep_run(tmp_path, "a", pushes)
    b_stats, b, _, _, _ = _lockstep_run(tmp_path, "b", pushes)
    # every tick applied the command answering its own state, in both runs: identical physics
    assert a_stats["timeouts"] == 0 and a_stats["lost"] == 0 and a_stats["ticks"] == 600
    assert np.array_equal(a["cmd_seq"], np.arange(600))
    assert np.array_equal(a["position"], b["position"])
    # the push was applied and published with its label, ramping up and down
    fy = [w.force[1] for w in a_wrench]
    assert {w.label for w in a_wrench} == {"poke"}          # the trailing zero too
    assert all(w.source == "push" for w in a_wrench)
    assert max(fy) == pytest.approx(20.0, abs=0.1) and fy[-1] == 0.0
    assert np.count_nonzero(a["push"][:, 1]) == len(fy) - 1
    # liveliness: up while running, gone after
    assert alive[:1] == ["SampleKind.PUT"] and "SampleKind.DELETE" in alive
    assert listening and all(is_loopback(addr) for addr, _ in listening), listening


def test_bad_pushes_file_is_one_line_error(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('[{"t0": -1, "duration": 0.2, "force": [1, 2, 3]}]')
    p = _sim(["--duration", "0.1", "--pushes", str(bad)], free_port(), tmp_path / "t.npz")
    out, err = p.communicate(timeout=60)
    assert p.returncode == 2 and "bad.json" in err and "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith("sim: error:")


def _speed(d, dt=1e-3):
    """End-effector speed along the tick log (m/s), smoothed over 20 ms."""
    x = d["position"]
    return np.linalg.norm(x[20:] - x[:-20], axis=1) / (20 * dt)


def test_hostile_commands_never_stop_the_robot_and_a_foreign_publisher_is_bounded(tmp_path):
    """Every hostile payload on the command key is dropped and counted, the process stays up, and a
    well-formed 10 m/s command from an unknown source moves the arm no faster than the robot's limit."""
    from bench.hostile import payloads

    port, log = free_port(), tmp_path / "ticks.bin"
    p = _sim(["--duration", "2.0", "--max-speed", "0.1"], port, log)
    template = VelocityCommand(t=0.0, seq=0, linear=[0.0, 0.0, 0.0], source="x").to_json()
    with open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"])) as s:
        states = []
        sub = s.declare_subscriber(KEYS.state, lambda smp: states.append(1))
        assert _wait_for(lambda: len(states) > 20)
        pub = s.declare_publisher(KEYS.cmd_ee_velocity, congestion_control=zenoh.CongestionControl.BLOCK)
        corpus = payloads(template)
        for _, payload in corpus:
            pub.put(payload)
        for k in range(600):                                # then 0.6 s of a fast foreign command
            pub.put(VelocityCommand(t=k * 1e-3, seq=k, linear=[10.0, 0.0, 0.0], source="intruder").encode())
            time.sleep(1e-3)
        stats = _finish(p)
        sub.undeclare()
        pub.undeclare()
    d = read_tick_log(log)
    assert stats["ticks"] == 2000 and stats["sources"].get("intruder", 0) > 100
    assert sum(stats["dropped"].values()) >= len(corpus) - 100     # a few mutations are valid messages
    assert np.linalg.norm(d["velocity_cmd"], axis=1).max() <= 0.1 + 1e-9
    assert _speed(d).max() < 0.1 * 1.15                 # the impedance tracks the bounded command
    assert d["position"][-1, 0] - d["position"][0, 0] > 0.02     # it did follow, within the bound


def test_accept_source_ignores_every_other_publisher(tmp_path):
    port, log = free_port(), tmp_path / "ticks.bin"
    p = _sim(["--duration", "1.0", "--accept-source", "policy"], port, log)
    with open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"])) as s:
        cmd = Commander(s, lambda st: [0.2, 0.0, 0.0], source="intruder")
        stats = _finish(p)
        cmd.close()
    d = read_tick_log(log)
    assert stats["dropped"].get("source", 0) > 100 and stats["commands"] == 0
    assert np.all(d["hold"]) and np.abs(d["position"] - d["position"][0]).max() < 3e-3


def test_tick_log_is_streamed_and_readable_after_sigkill(tmp_path):
    port, log = free_port(), tmp_path / "ticks.bin"
    p = _sim([], port, log)                              # runs until killed
    try:
        assert _wait_for(lambda: log.exists() and log.stat().st_size > 100_000, 60)
    finally:
        p.kill()
        p.communicate(timeout=30)
    d = read_tick_log(log)
    assert not d.complete and len(d.rows) >= 1000
    assert np.all(np.diff(d["t"]) > 0) and np.all(np.isfinite(d["position"]))


def test_per_tick_tables_stay_bounded():
    from sim.node import ANSWER_HORIZON, _Book

    book = _Book()
    for seq in range(5 * ANSWER_HORIZON):
        book.sent(seq, seq * 1e-3)
        if seq % 2:
            book.note_answer(seq, book._wall[seq % ANSWER_HORIZON] + 2e-4)
    assert len(book._seq) == ANSWER_HORIZON
    book.finalise_all()
    assert book.finalised == 5 * ANSWER_HORIZON and book.lost == book.finalised // 2
    assert book.latency_ms()["p50"] == pytest.approx(0.2)


@pytest.mark.parametrize("direction", [(100.0, -50.0, 0.0), (0.0, 10.0, 0.0)], ids=["out-of-reach", "sideways"])
def test_the_arm_keeps_its_speed_limit_with_stalls_ramps_from_rest_and_out_of_reach(tmp_path, direction):
    """A physical bound on a lockstep run: a publisher demanding 10 m/s or more (Foxglove's hostile flood,
    +x −y, towards and past the edge of the workspace; or sideways, within it) from the reach task's start,
    going silent for 110 ticks every 300 (the robot holds after its 50 ms deadline, then moves again). The
    commands the robot applies are bounded, and the arm itself — its measured end-effector speed in every
    published state — stays within 2 % of the limit: at the ramps' ends, moving again after each stall,
    and at full stretch. (Before: 2.4 x the limit at the stretch, 1.025 x moving again.)"""
    port, log = free_port(), tmp_path / "ticks.bin"
    p = _sim(["--lockstep", "--duration", "3.0", "--task", "reach", "--lockstep-timeout", "0.003"], port, log)
    with open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"])) as s:
        cmd = Commander(s, lambda st: None if st.seq % 300 >= 190 else list(direction), source="flood")
        stats = _finish(p, timeout=300)
        cmd.close()
    d = read_tick_log(log)
    limit = 0.25                                        # the robot's default speed limit
    assert stats["ticks"] == 3000 and stats["holds"] >= 9   # it held in every stall, and moved again after
    assert np.linalg.norm(d["velocity_cmd"], axis=1).max() <= limit + 1e-9
    speed = np.array([np.linalg.norm(st.ee_linear_velocity) for st in cmd.states])
    assert speed.size > 2000 and speed.max() <= 1.02 * limit, speed.max()
    assert _speed(d).max() <= 1.02 * limit
    assert np.linalg.norm(d["position"][-1, :2] - d["position"][0, :2]) > 0.15     # it went far, at the limit
