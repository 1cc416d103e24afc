"""serve.policy: the policy node on real zenoh sessions (loopback, free ports) with a real trained model.

The test plays the robot: it publishes ``lfd.RobotState`` messages and reads the commands back.
"""

import dataclasses
import json
import os
import queue
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from learn import Demos, fit, load_model, save_model
from learn.data import synthetic_reach
from learn.train import PRESETS
from serve.policy import PolicyNode, PolicySettings, query_info
from serve.swap import SwapSettings
from sim.bus.limits import VelocityLimits
from sim.bus.messages import Keys, RobotState, VelocityCommand
from sim.bus.transport import ZenohOptions, free_port, is_loopback, json_encoding, listening_addresses, open_session

TARGET = np.array([0.5, 0.0, 0.3])
ROBOT = "ptest"
KEYS = Keys(ROBOT)


def _demos(target: np.ndarray) -> Demos:
    return synthetic_reach(target)


@pytest.fixture(scope="module")
def model_file(tmp_path_factory) -> Path:
    settings = dataclasses.replace(PRESETS["fast"], iterations=60, rollout_weight=0.0)
    motion = fit(_demos(TARGET), settings=settings, progress=False, evaluate=False)
    path = tmp_path_factory.mktemp("models") / "reach.lfd"
    save_model(path, motion)
    return path


def _moved(model_file: Path, offset, out: Path) -> Path:
    """The same trained field with its target moved: a different motion, written atomically."""
    m = load_model(model_file)
    m.target_task = m.target_task + np.asarray(offset)
    save_model(out, m)
    return out


def _served_velocity(model_path: Path, x, max_speed: float = 0.2) -> np.ndarray:
    """What the policy answers at ``x`` once the acceleration limit has settled: the model's
    velocity, scaled down to ``max_speed``."""
    v = load_model(model_path).velocity(np.asarray(x, dtype=float))
    n = float(np.linalg.norm(v))
    return v if n <= max_speed else v * (max_speed / n)


def _state(seq: int, x, t: float | None = None) -> RobotState:
    z7 = [0.0] * 7
    return RobotState(t=seq * 1e-3 if t is None else t, seq=seq, joint_names=[f"j{i}" for i in range(7)],
                      q=z7, dq=z7, tau=z7, ee_position=list(map(float, x)),
                      ee_orientation=[1.0, 0.0, 0.0, 0.0], ee_linear_velocity=[0.0] * 3,
                      ee_angular_velocity=[0.0] * 3)


class Robot:
    """The test's side: a session connected to the policy, publishing states, collecting commands."""

    def __init__(self, session: zenoh.Session):
        self.session = session
        self.commands: queue.SimpleQueue = queue.SimpleQueue()
        self.pub = session.declare_publisher(KEYS.state, encoding=json_encoding("lfd.RobotState"))
        self.sub = session.declare_subscriber(KEYS.cmd_ee_velocity,
                                              lambda s: self.commands.put(s.payload.to_bytes()))

    def ask(self, state: RobotState, timeout: float = 2.0) -> VelocityCommand:
        """Publish ``state`` until its answer arrives (the first ones may precede discovery)."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            self.pub.put(state.encode())
            try:
                while True:
                    c = VelocityCommand.decode(self.commands.get(timeout=0.05))
                    if c.seq == state.seq and abs(c.t - state.t) < 1e-9:
                        return c
            except queue.Empty:
                continue
        raise AssertionError(f"no answer to state {state.seq}")

    def drain(self) -> list[VelocityCommand]:
        out = []
        while True:
            try:
                out.append(VelocityCommand.decode(self.commands.get_nowait()))
            except queue.Empty:
                return out


@pytest.fixture
def loop(model_file, tmp_path):
    """A PolicyNode in this process on its own session, and the test's robot session."""
    port = free_port()
    served = tmp_path / "served.lfd"
    served.write_bytes(model_file.read_bytes())
    settings = PolicySettings(model_path=served, robot=ROBOT, limits=VelocityLimits(max_speed=0.2, max_accel=4.0),
                              watchdog=0.05, poll_model=0.05, source="policy-under-test")
    with open_session(ZenohOptions(listen=[f"tcp/127.0.0.1:{port}"])) as ps, \
            open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"])) as rs:
        with PolicyNode(ps, settings) as node:
            robot = Robot(rs)
            yield node, robot, served


def test_answers_each_state_with_its_seq_bounded_and_towards_the_target(loop):
    node, robot, _ = loop
    x = TARGET + np.array([0.3, 0.2, -0.1])             # far: the learned speed is above the bound
    speeds = []
    for seq in range(200):
        c = robot.ask(_state(seq, x))
        v = np.asarray(c.linear)
        speeds.append(np.linalg.norm(v))
        assert c.source == "policy-under-test"
    assert max(speeds) <= 0.2 + 1e-9
    assert np.all(np.diff(speeds) <= 4.0 * 1e-3 + 1e-9)       # acceleration bound per 1 ms state
    raw = float(np.linalg.norm(node.model.velocity(x)))
    assert speeds[-1] == pytest.approx(min(raw, 0.2))    # the learned speed, bounded
    assert np.dot(v, TARGET - x) > 0.9 * np.linalg.norm(v) * np.linalg.norm(TARGET - x) * 0.5
    for _ in range(100):                                  # the last answer's statistics land just after it
        info = node.info()
        if info["states"] >= 200:
            break
        time.sleep(0.01)
    assert info["states"] >= 200 and info["latency_us"]["n"] >= 200
    assert info["model"]["kind"] == "discrete"


def test_flood_of_malformed_nan_and_foreign_messages_is_dropped_and_counted(loop):
    node, robot, _ = loop
    s = robot.session
    block = zenoh.CongestionControl.BLOCK              # every message of the flood reaches the node
    flood = s.declare_publisher(KEYS.state, congestion_control=block)
    foreign = s.declare_publisher(KEYS.state, encoding=json_encoding("foxglove.PoseInFrame"),
                                  congestion_control=block)
    nan_state = _state(5, [float("nan"), 0.0, 0.3]).to_json()      # json.dumps writes the NaN literal
    bad_payloads = [b"", b"\xff\xfe not json", b"[1, 2, 3]", b'{"seq": -1}', json.dumps(nan_state).encode(),
                    json.dumps({**_state(6, TARGET).to_json(), "frame_id": "camera"}).encode()]
    for i in range(3000):
        flood.put(bad_payloads[i % len(bad_payloads)])
        if i % 10 == 0:
            foreign.put(_state(7, TARGET).encode())
    for seq in range(10, 20):                          # the loop still answers
        c = robot.ask(_state(seq, TARGET + 0.05))
        assert np.all(np.isfinite(c.linear))
    for _ in range(100):                                # the last answer's statistics land just after it
        info = query_info(robot.session, ROBOT)         # the queryable, over zenoh
        if info["states"] >= 10:
            break
        time.sleep(0.01)
    d = info["dropped"]
    assert d["malformed"] > 100 and d["foreign"] > 100 and d["nonfinite"] > 100, d
    assert info["states"] >= 10
    foreign.undeclare()
    flood.undeclare()


def test_watchdog_sends_zero_velocity_when_states_stop(loop):
    node, robot, _ = loop
    x = TARGET + np.array([0.1, 0.0, 0.0])
    for seq in range(50):
        c = robot.ask(_state(seq, x))
    assert np.linalg.norm(c.linear) > 0.01
    robot.drain()
    time.sleep(0.3)                                    # states stopped
    after = robot.drain()
    assert after, "the watchdog publishes while states are missing"
    assert all(np.allclose(c.linear, 0.0) for c in after)
    assert node.info()["watchdog_trips"] == 1
    c = robot.ask(_state(60, x, t=1.0))               # states back: motion resumes from rest
    assert 0 < np.linalg.norm(c.linear) <= 4.0 * 1e-3 + 1e-12


def test_second_unknown_publisher_on_the_command_key_is_reported(loop, caplog):
    node, robot, _ = loop
    intruder = robot.session.declare_publisher(KEYS.cmd_ee_velocity)
    with caplog.at_level("WARNING", logger="serve.policy"):
        for _ in range(40):
            intruder.put(VelocityCommand(t=0.0, seq=1, linear=[0.1, 0, 0], source="joystick").encode())
            time.sleep(0.01)
            if "joystick" in node.info()["unknown_publishers"]:
                break
    pubs = node.info()["unknown_publishers"]
    assert "joystick" in pubs and pubs["joystick"]["count"] >= 1
    assert "policy-under-test" not in pubs                 # our own commands are not "unknown"
    assert any("joystick" in r.getMessage() for r in caplog.records)
    intruder.undeclare()


def _answers_while(robot, x, seconds: float, start_seq: int):
    """Publish states at ~500 Hz for ``seconds``; every one must be answered."""
    out, seq, t_end = [], start_seq, time.monotonic() + seconds
    while time.monotonic() < t_end:
        out.append(robot.ask(_state(seq, x, t=seq * 1e-3), timeout=1.0))
        seq += 1
    return out, seq


def _answers_until(robot, x, done, start_seq: int, after: int = 300, timeout: float = 15.0):
    """Publish states until ``done()`` holds, then ``after`` states more; every one must be answered.

    Waits for the event, not for a fixed time: a loaded machine loads the new model later. ``after``
    counts states (1 ms apart in state time, which the acceleration limit follows), not seconds, so
    the answers have the same time to turn towards a new target however slow the machine."""
    out, seq, deadline, seq_done = [], start_seq, time.monotonic() + timeout, None
    while True:
        out.append(robot.ask(_state(seq, x, t=seq * 1e-3), timeout=1.0))
        seq += 1
        if seq_done is None and done():
            seq_done = seq
        if (seq_done is not None and seq - seq_done >= after) or time.monotonic() > deadline:
            return out, seq                 # past the deadline the asserts say what did not happen


def test_model_file_swap_and_put_change_the_motion_without_missing_a_state(loop, model_file, tmp_path):
    node, robot, served = loop
    x = TARGET.copy()                                   # at the first target: no motion
    before, seq = _answers_while(robot, x, 0.3, 0)
    assert np.linalg.norm(before[-1].linear) < 0.02
    # 1) the served file is replaced on disk (atomically, as save_model does): target 10 cm along +y
    _moved(model_file, [0.0, 0.1, 0.0], served)
    swapped, seq = _answers_until(robot, x, lambda: node.stats.model_swaps >= 1, seq)
    assert node.info()["model_swaps"] == 1
    assert swapped[-1].linear[1] > 0.05                # now it moves towards +y
    assert np.allclose(swapped[-1].linear, _served_velocity(served, x), atol=1e-6)
    # 2) a put on <robot>/policy/model names another file: target 10 cm along -x
    other = _moved(model_file, [-0.1, 0.0, 0.0], tmp_path / "other.lfd")
    robot.session.put(KEYS.policy_model, str(other).encode())
    put, seq = _answers_until(robot, x, lambda: node.stats.model_swaps >= 2, seq)
    assert node.info()["model_swaps"] == 2
    # exactly the other model's (bounded) velocity, which is not the first swap's
    assert np.allclose(put[-1].linear, _served_velocity(other, x), atol=1e-6)
    assert np.linalg.norm(np.subtract(put[-1].linear, swapped[-1].linear)) > 0.05
    # 3) a bad path keeps the current model
    robot.session.put(KEYS.policy_model, str(tmp_path / "missing.lfd").encode())
    (tmp_path / "junk.lfd").write_bytes(b"not a model")
    robot.session.put(KEYS.policy_model, str(tmp_path / "junk.lfd").encode())
    kept, seq = _answers_until(robot, x, lambda: node.stats.model_errors >= 2, seq)
    info = node.info()
    assert info["model_errors"] == 2 and info["model_swaps"] == 2
    assert np.allclose(kept[-1].linear, put[-1].linear, atol=1e-6)       # still the put model
    assert info["model"]["path"] == str(other)


def _serve(args, port):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "serve.cli", *args, "--listen", f"tcp/127.0.0.1:{port}"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def test_serve_start_bad_model_is_one_line_error(tmp_path):
    bad = tmp_path / "bad.lfd"
    bad.write_bytes(b"\x89PNG not a model")
    p = _serve(["start", "--model", str(bad)], free_port())
    out, err = p.communicate(timeout=60)
    assert p.returncode == 2
    assert err.strip().splitlines()[-1].startswith("serve: error:") and "bad.lfd" in err
    assert "Traceback" not in err


def test_serve_start_answers_info_and_stops_cleanly_on_ctrl_c(model_file):
    port = free_port()
    p = _serve(["start", "--model", str(model_file), "--robot", ROBOT], port)
    try:
        with open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"])) as s:
            info = None
            for _ in range(100):
                try:
                    info = query_info(s, ROBOT, timeout=0.5)
                    break
                except TimeoutError:
                    time.sleep(0.1)
            assert info is not None and info["model"]["path"] == str(model_file)
        listening = listening_addresses(p.pid)
        assert ("127.0.0.1", port) in listening and all(is_loopback(a) for a, _ in listening), listening
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=20)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    assert "Traceback" not in err


def test_hostile_states_never_stop_the_control_loop(loop):
    from bench.hostile import payloads

    node, robot, _ = loop
    pub = robot.session.declare_publisher(KEYS.state, congestion_control=zenoh.CongestionControl.BLOCK)
    corpus = payloads(_state(3, TARGET).to_json())
    for _, payload in corpus:
        pub.put(payload)
    for seq in range(100, 110):                        # the loop still answers, and is the same loop
        c = robot.ask(_state(seq, TARGET + 0.05), timeout=10.0)
        assert np.all(np.isfinite(c.linear))
    info = node.info()
    assert info["control"] == {"alive": True, "restarts": 0, "fatal": None}
    assert sum(info["dropped"].values()) >= len(corpus) - 200     # some mutations are valid states
    pub.undeclare()


class _Exploding:
    """A served model whose velocity raises: what a bug in a model or the hot path looks like."""

    def __init__(self, model, times: int):
        self.model, self.left = model, times
        self.kind, self.target, self.metadata, self.dim = model.kind, model.target, model.metadata, model.dim

    def velocity_point(self, x):
        if self.left > 0:
            self.left -= 1
            raise RuntimeError("boom")
        return self.model.velocity_point(x)


def test_a_dying_control_loop_is_restarted_then_stops_the_node_loudly(loop, caplog):
    node, robot, _ = loop
    good = node.model
    node._model = _Exploding(good, times=2)
    with caplog.at_level("ERROR", logger="sim.supervisor"):
        c = robot.ask(_state(1, TARGET + 0.05), timeout=10.0)     # answered after two restarts
    assert np.all(np.isfinite(c.linear))
    info = node.info()
    assert info["control"]["restarts"] == 2 and info["control"]["alive"]
    assert any("policy-control died" in r.getMessage() for r in caplog.records)
    node._model = _Exploding(good, times=1000)                    # a fault restarting does not cure
    t_end = time.monotonic() + 10.0
    seq = 10
    while not node.stopped.is_set() and time.monotonic() < t_end:
        robot.pub.put(_state(seq, TARGET + 0.05).encode())
        seq += 1
        time.sleep(0.01)
    assert node.stopped.is_set() and "policy-control died" in node.fatal
    assert not node.info()["control"]["alive"]


class _Answering:
    """A served model that answers every point with ``velocity``: what a model gone wrong far out looks like."""

    def __init__(self, model, velocity):
        self.velocity = velocity
        self.kind, self.target, self.metadata, self.dim = model.kind, model.target, model.metadata, model.dim

    def velocity_point(self, x):
        return self.velocity


@pytest.mark.parametrize("bad", [(float("nan"), 0.0, 0.0), (1e308, 1e308, 0.0), (0.1, 0.2), (float("inf"),) * 3],
                         ids=["nan", "sum-overflows", "two-numbers", "inf"])
def test_a_non_finite_or_misshaped_model_velocity_is_answered_with_zero(loop, bad):
    node, robot, _ = loop
    good, far = node.model, TARGET + np.array([0.3, 0.2, -0.1])
    for seq in range(1, 80):                                      # up to the speed bound (0.2 m/s at 4 m/s²)
        moving = np.asarray(robot.ask(_state(seq, far)).linear)
    before = node.info()["dropped"]["nonfinite"]
    node._model = _Answering(good, bad)
    c = np.asarray(robot.ask(_state(80, far)).linear)
    # the desired velocity is zero: the command slows down by one state's worth of the acceleration bound
    assert np.all(np.isfinite(c)) and np.linalg.norm(moving) == pytest.approx(0.2)
    assert np.linalg.norm(moving - c) == pytest.approx(4.0 * 1e-3) and np.dot(c, moving) > 0
    assert node.info()["dropped"]["nonfinite"] == before + 1
    node._model = good
    assert np.linalg.norm(robot.ask(_state(81, far)).linear) > np.linalg.norm(c)      # served again
    assert node.info()["control"] == {"alive": True, "restarts": 0, "fatal": None}


def test_hostile_model_puts_are_refused_and_the_old_model_keeps_serving(loop, model_file, tmp_path, caplog):
    from bench.hostile import model_paths, zero_weights_model

    node, robot, _ = loop
    failing = zero_weights_model(model_file, tmp_path / "zero.lfd")
    bad = model_paths(tmp_path / "hostile", failing)
    raw = [b"\xff\xfe", b"", b"a\x00b", b"x" * 100_000]
    with caplog.at_level("WARNING", logger="serve.policy"):
        # BLOCK: zenoh's default drops a put when its queue is congested (the 100 kB one went, on a busy machine)
        for _, path in bad:
            robot.session.put(KEYS.policy_model, path.encode(), congestion_control=zenoh.CongestionControl.BLOCK)
        for payload in raw:
            robot.session.put(KEYS.policy_model, payload, congestion_control=zenoh.CongestionControl.BLOCK)
        x = TARGET + np.array([0.05, 0.0, 0.0])
        # twelve loads, each refused after its own checks: seconds apiece on a loaded machine (waits for the count)
        answers, _ = _answers_until(robot, x, lambda: node.stats.model_errors >= len(bad) + len(raw), 0, timeout=90.0)
    info = query_info(robot.session, ROBOT)
    assert info["model_errors"] == len(bad) + len(raw) and info["model_swaps"] == 0
    assert info["model"]["path"] == str(node.settings.model_path)
    assert info["last_model_error"] == info["model_refusals"][-1]["reason"]
    refusals = [r.getMessage() for r in caplog.records if "model not swapped" in r.getMessage()]
    assert len(refusals) == len(bad) + len(raw)
    for _, path in bad:                          # each one refused, with its path named
        assert any(path in r for r in refusals), path
    assert sum("not UTF-8" in r or "not a path" in r or "NUL" in r for r in refusals) == len(raw)
    assert all(np.dot(a.linear, TARGET - x) > 0 for a in answers[-5:])     # the old model still drives


def test_model_puts_outside_the_model_directory_are_refused(model_file, tmp_path):
    allowed = tmp_path / "models"
    allowed.mkdir()
    inside = allowed / "m.lfd"
    inside.write_bytes(model_file.read_bytes())
    outside = tmp_path / "outside.lfd"
    outside.write_bytes(model_file.read_bytes())
    (allowed / "escape.lfd").symlink_to(outside)
    settings = PolicySettings(model_path=inside, robot=ROBOT, swap=SwapSettings(model_dir=allowed))
    port = free_port()
    with open_session(ZenohOptions(listen=[f"tcp/127.0.0.1:{port}"])) as ps, PolicyNode(ps, settings) as node:
        for path in (outside, allowed / "escape.lfd", allowed / "m.lfd"):
            node._model_requested(type("S", (), {"payload": zenoh.ZBytes(str(path).encode())})())
        t_end = time.monotonic() + 20
        while node.stats.model_errors + node.stats.model_swaps < 3 and time.monotonic() < t_end:
            time.sleep(0.05)
        info = node.info()
    assert info["model_errors"] == 2 and info["model_swaps"] == 1
    assert all("outside the model directory" in r["reason"] for r in info["model_refusals"])
