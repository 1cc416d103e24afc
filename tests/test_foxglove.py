"""The Foxglove face, proven with a third-party client (plain ``websockets`` + Google ``protobuf`` +
``jsonschema``, :mod:`bench.foxglove_client`) against a real ``sim run --foxglove`` process:
every channel advertised and decodable, Teleop-panel twists move the arm, and hostile client
traffic is dropped, counted, logged, and never moves the arm faster than the robot's limit."""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import time
from contextlib import contextmanager

import numpy as np
import pytest

from bench.foxglove_client import FoxgloveClient, twist
from sim.bus.transport import free_port
from sim.ticklog import read_tick_log

ROBOT = "panda"
TOPICS = {"/panda/scene", "/tf", "/panda/ee_pose", "/panda/state", "/panda/metrics", "/panda/wrench/external",
          "/panda/policy/info", "/panda/teleop/stats", "/log"}


def _start(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "sim.cli", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
    try:
        proc.wait(20)
    except subprocess.TimeoutExpired:
        proc.kill()


@contextmanager
def sim_with_view(*extra: str, own_process: bool = False):
    """``sim run --foxglove``, or ``sim run`` and ``sim view`` following it over zenoh (``own_process``):
    yields the view's port and the process that serves it."""
    port, zport = free_port(), free_port()
    view = ["--foxglove", f"127.0.0.1:{port}"]
    robot = _start("run", "--listen", f"tcp/127.0.0.1:{zport}", "--task", "reach", *extra,
                   *([] if own_process else view))
    viewer = _start("view", "--connect", f"tcp/127.0.0.1:{zport}", "--task", "reach", *view) if own_process else None
    try:
        yield port, viewer or robot
    finally:
        for proc in (viewer, robot):
            if proc is not None:
                _stop(proc)


async def _connect(port: int, proc) -> FoxgloveClient:
    for _ in range(200):
        if proc.poll() is not None:
            raise AssertionError(f"{' '.join(proc.args[2:4])} exited: {proc.stderr.read()[-2000:]}")
        try:
            return await FoxgloveClient.connect(f"ws://127.0.0.1:{port}")
        except OSError:
            await asyncio.sleep(0.1)
    raise AssertionError("the Foxglove view never listened")


def _positions(client: FoxgloveClient, got) -> np.ndarray:
    out = []
    for r in got:
        if r.topic == "/panda/state":
            s = client.decode(r)
            p = s["ee_pose"]["position"]
            out.append([s["timestamp"]["sec"] + 1e-9 * s["timestamp"]["nsec"], p["x"], p["y"], p["z"],
                        np.linalg.norm([s["ee_twist"]["linear"][k] for k in "xyz"])])
    return np.array(out)


@pytest.mark.parametrize("own_process", [False, True], ids=["in the robot", "sim view"])
def test_a_third_party_client_sees_every_channel_and_drives_the_arm_with_teleop_twists(own_process):
    """The same view whether the robot's process serves it or ``sim view`` follows the robot over zenoh
    from a process of its own — which then runs, every thread of it, in the idle class."""
    async def session(port, proc):
        c = await _connect(port, proc)
        assert set(c.server_info["capabilities"]) == {"clientPublish", "assets"}      # assets: the link meshes
        assert "json" in c.server_info["supportedEncodings"]
        await c.wait_for_channels(TOPICS)
        await c.subscribe()
        first, t_end = [], time.monotonic() + 90      # `sim view` is up before the robot it follows is
        while not any(r.topic == "/panda/state" for r in first):
            assert time.monotonic() < t_end and proc.poll() is None, "no /panda/state from the view"
            first += await c.receive(0.2)
        quiet = await c.receive(1.5)
        before = first + quiet
        cmd = await c.advertise("/cmd_vel")
        moving = []
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:            # the Teleop panel re-publishes at its rate while pressed
            await c.publish(cmd, twist(y=-0.15))
            moving += await c.receive(0.05)
        await c.publish(cmd, twist())                  # the panel's stop (button, or "stop on release")
        after = await c.receive(1.0)
        await c.close()
        return c, before, quiet, moving, after

    with sim_with_view(own_process=own_process) as (port, proc):
        c, before, quiet, moving, after = asyncio.run(session(port, proc))
        if own_process:
            threads = [int(t) for t in os.listdir(f"/proc/{proc.pid}/task")]
            assert len(threads) > 3 and {os.sched_getscheduler(t) for t in threads} == {os.SCHED_IDLE}, threads
    if own_process:     # it followed the robot's 50 Hz states, not each of its 1 kHz ones
        stats = json.loads(proc.stderr.read().strip().splitlines()[-1])
        assert stats["following"] == [f"{ROBOT}/state/sampled", f"{ROBOT}/wrench/external"], stats
    seen = {r.topic for r in before}
    assert TOPICS - {"/panda/policy/info", "/log"} <= seen, f"no messages on {TOPICS - seen}"

    scene = [c.decode(r) for r in before if r.topic == "/panda/scene"]
    links = {e.id: e for s in scene for e in s.entities if e.id.startswith("link/")}
    assert len(links) == 11 and all(e.frame_locked and e.frame_id == e.id[5:] and e.models[0].url.endswith(".glb")
                                    for e in links.values())                     # the Panda's meshes, on /tf
    static = {e.id for s in scene for e in s.entities}
    assert {"table", "target", "ee_path", "push"} <= static
    target = [e for s in scene for e in s.entities if e.id == "target"][-1]
    assert np.allclose([target.spheres[0].pose.position.x, target.spheres[0].pose.position.z], [0.5, 0.25])
    tf = [c.decode(r) for r in before if r.topic == "/tf"][-1]
    assert len(tf.transforms) == 13 and tf.transforms[-1].child_frame_id == "panda_grasptarget"
    metrics = [c.decode(r) for r in before if r.topic == "/panda/metrics"][-1]
    assert metrics["distance"] > 0 and "lyapunov" not in metrics           # no policy: no V(x)
    # ≥ 30 Hz: states over the quiet second and a half
    st = _positions(c, quiet)
    rate = (len(st) - 1) / (st[-1, 0] - st[0, 0])
    assert rate >= 25, rate      # the view's 30 Hz on a loaded 2-core machine; the benchmark gives the figure

    p0 = _positions(c, before)[-1, 1:4]
    path = _positions(c, moving + after)
    p1 = path[-1, 1:4]
    d = p1 - p0
    assert d[1] <= -0.05, f"the arm moved {d} m, not 5 cm along -y"
    assert abs(d[0]) < 0.02 and abs(d[2]) < 0.02, d
    assert path[:, 4].max() <= 0.25 * 1.05       # the robot's own speed limit (default 0.25 m/s)
    assert np.linalg.norm(np.diff(path[-5:, 1:4], axis=0), axis=1).max() < 1e-3    # stopped after the twists


def _refused(payload: bytes) -> bool:
    from sim.bus.messages import MessageError, Twist
    from sim.faces.foxglove import MAX_CLIENT_MESSAGE

    try:
        Twist.decode(payload, "/cmd_vel", MAX_CLIENT_MESSAGE)
    except MessageError:
        return True
    return False


async def _until_accounted(c: FoxgloveClient, n: int, got: list, timeout: float = 60.0) -> dict:
    """Read until the view's stats account for ``n`` client messages (handled, or dropped before)."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        got += await c.receive(0.25)
        stats = [c.decode(r) for r in got if r.topic == "/panda/teleop/stats"]
        if stats:
            st = stats[-1]
            if st["received"] + st["dropped"].get("oversize", 0) + st["dropped"].get("overflow", 0) >= n:
                return st
    raise AssertionError(f"the view accounted for fewer than {n} messages: {stats[-1] if stats else None}")


def test_hostile_client_traffic_is_dropped_counted_logged_and_never_speeds_the_arm_past_its_limit(tmp_path):
    from bench.hostile import payloads

    async def session(port, proc):
        c = await _connect(port, proc)
        await c.wait_for_channels(TOPICS)
        await c.subscribe({"/panda/state", "/panda/teleop/stats"})
        cmd = await c.advertise("/cmd_vel")
        other = await c.advertise("/not/ours")
        got: list = []
        for p in corpus:                                       # malformed, NaN, huge, nested, 10 MB ...
            await c.publish(cmd, p)
        await c.publish(cmd, b'{"linear": {"x": NaN, "y": 0, "z": 0}}')
        await c.publish(other, twist(x=0.1))                   # an unknown topic
        await c.publish(99, twist(x=0.1))                      # a channel never advertised (the SDK drops it)
        hostile = await _until_accounted(c, len(corpus) + 2, got)
        t_end = time.monotonic() + 2.0
        n = 0
        while time.monotonic() < t_end:                        # a flood of absurd but well-formed twists
            for _ in range(200):
                await c.publish(cmd, twist(x=100.0, y=-50.0))
                n += 1
            got += await c.receive(0.01)
        flood = await _until_accounted(c, len(corpus) + 2 + n, got)
        got += await c.receive(1.0)
        await c.close()
        return c, got, hostile, flood

    corpus = [p for _, p in payloads(json.loads(twist(x=0.1)), big=True)]
    ticks = tmp_path / "ticks.bin"
    with sim_with_view("--tick-log", str(ticks)) as (port, proc):
        c, got, hostile, flood = asyncio.run(session(port, proc))
        proc.terminate()
        _, err = proc.communicate(timeout=20)
    dropped = hostile["dropped"]
    refused = sum(1 for p in corpus if _refused(p)) + 1                 # + the NaN literal
    assert dropped["malformed"] + dropped["oversize"] == refused, (dropped, refused)   # every one counted ...
    assert dropped["oversize"] >= 2 and dropped["unknown topic"] == 1
    assert "dropped (malformed)" in err and "dropped (unknown topic)" in err and "dropped (oversize)" in err
    assert "Traceback" not in err                                       # ... logged, and nothing died
    assert flood["commands"] <= 100 * 30                               # commands at 100 Hz, whatever arrives
    applied = np.linalg.norm(read_tick_log(ticks)["velocity_cmd"], axis=1)
    assert applied.max() <= 0.25 + 1e-9, applied.max()         # the robot's limit, whatever was sent
    path = _positions(c, got)
    speed = path[:, 4]
    assert speed.max() <= 0.25 * 1.15, speed.max()              # measured: the impedance tracking's overshoot
    moved = path[-1, 1:4] - path[0, 1:4]
    assert moved[0] > 0.05 and moved[1] < -0.02                 # the bounded flood still drove it


def test_serve_start_foxglove_shows_the_served_models_target_and_its_lyapunov_function(tmp_path):
    import dataclasses

    from learn import fit, save_model
    from learn.data import synthetic_reach
    from learn.train import PRESETS

    target = np.array([0.5, 0.0, 0.3])
    motion = fit(synthetic_reach(target), settings=dataclasses.replace(PRESETS["fast"], iterations=40,
                                                                      rollout_weight=0.0),
                 progress=False, evaluate=False)
    model = tmp_path / "reach.lfd"
    save_model(model, motion)
    zport, fport, robot = free_port(), free_port(), "fxserve"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    policy = subprocess.Popen([sys.executable, "-m", "serve.cli", "start", "--model", str(model), "--robot", robot,
                               "--listen", f"tcp/127.0.0.1:{zport}", "--foxglove", f"127.0.0.1:{fport}"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
    sim = subprocess.Popen([sys.executable, "-m", "sim.cli", "run", "--robot", robot, "--duration", "30",
                            "--start", "0.42,0.1,0.35", "--connect", f"tcp/127.0.0.1:{zport}"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)

    async def session():
        c = await _connect(fport, policy)
        topics = {t.replace("/panda/", f"/{robot}/") for t in TOPICS}
        await c.wait_for_channels(topics)
        await c.subscribe({f"/{robot}/metrics", f"/{robot}/scene", f"/{robot}/policy/info"})
        got, t_end = [], time.monotonic() + 60
        while time.monotonic() < t_end:         # until 3 s of served states were seen (the policy loads torch)
            got += await c.receive(0.5)
            if sum(1 for r in got if r.topic == f"/{robot}/metrics" and c.decode(r).get("lyapunov") is not None) > 90:
                break
        await c.close()
        return c, got

    try:
        c, got = asyncio.run(session())
    finally:
        for p in (sim, policy):
            p.terminate()
            p.wait(20)
    metrics = [c.decode(r) for r in got if r.topic == f"/{robot}/metrics"]
    V = [m["lyapunov"] for m in metrics if "lyapunov" in m]
    d = [m["distance"] for m in metrics]
    assert len(V) > 90 and V[-1] < V[0] and d[-1] < d[0]          # served: V(x) and distance fall
    info = [c.decode(r) for r in got if r.topic == f"/{robot}/policy/info"]
    assert info and info[-1]["model"]["path"] == str(model) and info[-1]["states"] > 0
    scene = [c.decode(r) for r in got if r.topic == f"/{robot}/scene"]
    tgt = [e for s in scene for e in s.entities if e.id == "target"][-1].spheres[0].pose.position
    assert np.allclose([tgt.x, tgt.y, tgt.z], motion.target, atol=1e-6)


def test_episodes_twists_and_pushes_from_foxglove_are_recorded_with_their_source(tmp_path):
    """``collect teleop --foxglove`` without the keyboard: a Foxglove client starts, stops and discards
    episodes (Publish panel on /<robot>/episode/control), drives (/cmd_vel) and pushes (/<robot>/push)."""
    import threading

    from collect.reader import read_recording
    from collect.teleop import teleop
    from sim.bus.transport import ZenohOptions
    from test_schemas_foxglove import validate_recording

    robot, port, out = "fxrec", free_port(), tmp_path / "foxglove.mcap"
    stop, result = threading.Event(), {}
    runner = threading.Thread(target=lambda: result.update(s=teleop(
        out, task="reach", foxglove=("127.0.0.1", port), keyboard=False, robot=robot, stop=stop,
        zenoh_options=ZenohOptions(listen=[f"tcp/127.0.0.1:{free_port()}"], connect=[f"tcp/127.0.0.1:{free_port()}"]))))
    runner.start()

    async def person():
        for _ in range(300):
            try:
                c = await FoxgloveClient.connect(f"ws://127.0.0.1:{port}")
                break
            except OSError:
                await asyncio.sleep(0.1)
        await c.wait_for_channels({f"/{robot}/state"})
        await c.subscribe({f"/{robot}/state", f"/{robot}/metrics"})
        cmd = await c.advertise("/cmd_vel")
        episode = await c.advertise(f"/{robot}/episode/control", schema_name="lfd.EpisodeControl")
        push = await c.advertise(f"/{robot}/push", schema_name="lfd.PushRequest")
        got = await c.receive(1.0)

        async def drive(v, seconds):
            nonlocal got
            t_end = time.monotonic() + seconds
            while time.monotonic() < t_end:
                await c.publish(cmd, twist(*v))
                got += await c.receive(0.05)

        await c.publish(episode, b'{"action": "start"}')
        await drive((0.1, 0.0, 0.0), 1.0)
        await c.publish(push, b"{}")                          # the default push, mid-episode
        got += await c.receive(0.8)
        await c.publish(episode, b'{"action": "stop"}')
        got += await c.receive(0.5)
        await c.publish(episode, b'{"action": "start"}')
        await drive((0.0, 0.0, 0.1), 0.6)
        await c.publish(episode, b'{"action": "discard"}')     # the open one
        got += await c.receive(0.5)
        await c.close()
        return c, got

    try:
        c, got = asyncio.run(person())
    finally:
        stop.set()
        runner.join(60)
    assert not runner.is_alive()
    summary = result["s"]
    assert (summary.episodes_complete, summary.episodes_discarded) == (1, 1), summary
    metrics = [c.decode(r) for r in got if r.topic == f"/{robot}/metrics"]
    assert any(m["recording"] for m in metrics) and not metrics[0]["recording"]
    validate_recording(out)
    rec = read_recording(out)
    assert [e.status for e in rec.episodes] == ["complete", "discarded"]
    e0 = rec.episodes[0]
    assert e0.ee_position[-1][0] - e0.ee_position[0][0] > 0.05            # the twists moved it +x
    assert set(e0.meta.settings["sources"]) == {"foxglove/teleop"}
    pushes = e0.wrenches.of_source("push")
    assert pushes.t.size and np.abs(pushes.force[:, 1]).max() > 25         # the 30 N default push acted


def test_a_followed_robot_without_sampled_states_is_shown_from_every_state_and_ours_only_from_sampled_ones():
    """``LiveView.follow`` (``sim view``) takes ``<robot>/state`` until a well-formed state comes on
    ``<robot>/state/sampled``, then only the sampled ones: a third-party robot is still drawn, and garbage
    on the sampled key is counted, not followed."""
    from contextlib import closing
    from itertools import count

    from sim.bus.messages import Keys
    from sim.bus.transport import ZenohOptions, open_session
    from sim.faces.foxglove import FoxgloveSettings, LiveView
    from sim.world.panda import KinematicTwin

    keys, port, seqs = Keys("follow"), free_port(), count()

    def feed(pub, until, seconds: float = 30.0) -> bool:
        """States with fresh seqs every 10 ms until ``until()`` (a busy machine slows the view's frames)."""
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            seq = next(seqs)
            pub.put(twin.panda.state(seq, t=1e-3 * seq).encode())
            time.sleep(0.01)
            if until():
                return True
        return False

    with closing(KinematicTwin()) as twin, \
            open_session(ZenohOptions(listen=[f"tcp/127.0.0.1:{port}"], connect=[])) as a, \
            open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"])) as b, \
            LiveView(a, keys, FoxgloveSettings(host="127.0.0.1", port=free_port())) as view:
        view.follow()
        assert view.following() == sorted([keys.state, keys.state_sampled, keys.wrench_external])
        every, sampled = b.declare_publisher(keys.state), b.declare_publisher(keys.state_sampled)
        assert feed(every, lambda: view.frames >= 5), "no frame from a robot without sampled states"
        assert keys.state in view.following()                     # nothing sampled yet: it keeps following
        for garbage in (b"{not json", b'{"seq": NaN}', b"\xff" * 100):
            sampled.put(garbage)
            frames = view.frames
            assert feed(every, lambda: view.frames > frames + 1)   # still drawn from every state
        assert view.drops.counts().get("malformed", 0) >= 3 and keys.state in view.following()
        assert feed(sampled, lambda: keys.state not in view.following()), view.following()
        assert view.following() == sorted([keys.state_sampled, keys.wrench_external])
        frames = view.frames
        assert feed(sampled, lambda: view.frames > frames + 3), "no frame from sampled states"
        every.undeclare()
        sampled.undeclare()
