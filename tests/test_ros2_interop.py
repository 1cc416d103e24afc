"""Interop with an independent ROS 2-over-zenoh implementation: zenoh-ros2-sdk (pure Python; it computes rmw_zenoh's
keys, tokens, type hashes and attachments itself) sees and drives `sim run --ros2`, and drives `serve start --ros2`
with its own poses. Router, robot and policy are separate processes on loopback; the SDK runs in this process.

The SDK's message registry is pointed at local definitions written from rosbags' Jazzy type store (its type-hash
computation is its own); cloning message repositories at run time is made to fail the test."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh

from sim.bus import rmw_zenoh as rz
from sim.bus import ros2
from sim.bus.transport import ZenohOptions, free_port, open_session

ROBOT = "panda"
TOPICS = {"/panda/joint_states": "sensor_msgs/msg/JointState", "/panda/ee_pose": "geometry_msgs/msg/PoseStamped",
          "/panda/ee_twist": "geometry_msgs/msg/TwistStamped", "/panda/wrench/external": "geometry_msgs/msg/WrenchStamped",
          "/tf": "tf2_msgs/msg/TFMessage", "/clock": "rosgraph_msgs/msg/Clock",
          "/panda/cmd/ee_velocity": "geometry_msgs/msg/TwistStamped", "/cmd_vel": "geometry_msgs/msg/Twist"}
PACKAGES = ("builtin_interfaces", "std_msgs", "geometry_msgs", "sensor_msgs", "tf2_msgs", "rosgraph_msgs")


def _py(*args):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def _stop(p, timeout=30):
    if p.poll() is None:
        p.send_signal(signal.SIGINT)
    try:
        _, err = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        raise
    return err


@pytest.fixture(scope="module")
def sdk(tmp_path_factory):
    try:
        import zenoh_ros2_sdk
        import zenoh_ros2_sdk._cache as cache
        import zenoh_ros2_sdk.message_registry as registry
    except ImportError as e:
        pytest.fail(f"zenoh-ros2-sdk is missing ({e}): pip install -e '.[test]' (pins zenoh-ros2-sdk==0.1.8)")
    messages = tmp_path_factory.mktemp("msg")
    for typename in ros2.TYPESTORE.types:
        pkg, kind, name = typename.split("/")
        if pkg in PACKAGES and kind == "msg":
            text = ros2.msgdef(typename).split("=" * 80)[0]     # the type's own section, not its dependencies
            (messages / pkg / "msg").mkdir(parents=True, exist_ok=True)
            (messages / pkg / "msg" / f"{name}.msg").write_text(text)

    def no_clone(*a, **k):
        raise AssertionError(f"zenoh-ros2-sdk tried to clone message repositories: {a}")

    cache.clone_to_cache = registry.clone_to_cache = no_clone
    registry._registry = None
    zenoh_ros2_sdk.get_registry(messages_dir=str(messages))
    yield zenoh_ros2_sdk
    from zenoh_ros2_sdk.session import ZenohSession
    if ZenohSession._instance is not None:
        ZenohSession._instance.close()


@pytest.fixture(scope="module")
def router():
    port = free_port()
    p = _py("-m", "serve.cli", "router", "--listen", f"tcp/127.0.0.1:{port}")
    assert "router" in p.stderr.readline()
    yield port
    _stop(p)


def _wait(cond, timeout, what):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if cond():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def test_an_independent_ros2_peer_sees_decodes_and_drives_the_robot(sdk, router, tmp_path):
    sim = _py("-m", "sim.cli", "run", "--ros2", "--robot", ROBOT, "--connect", f"tcp/127.0.0.1:{router}",
              "--duration", "120")
    try:
        # the graph: our node and every topic with its type, through the SDK's liveliness query
        seen = {}
        def listed():
            seen.update(dict(sdk.get_topic_names_and_types(router_port=router, timeout=0.5)))
            return all(t in seen for t in TOPICS)
        _wait(lambda: listed() or sim.poll() is not None, 120, "our topics in the SDK's graph")
        assert sim.poll() is None, sim.stderr.read()
        for topic, typename in TOPICS.items():
            assert seen[topic] == [typename], (topic, seen[topic])
        infos = []          # the SDK answers None when its liveliness query times out: ask again
        _wait(lambda: infos.append(sdk.get_topic_info("/panda/ee_pose", router_port=router, timeout=1.0,
                                                      verbose=True)) or infos[-1] is not None,
              30, "the SDK's topic info for /panda/ee_pose")
        info = infos[-1]
        pubs = [(e.node_namespace, e.node_name, e.type_hash) for e in info.publishers]
        assert ("/", "panda_sim", ros2.type_hash(ros2.POSE_STAMPED)) in pubs, pubs

        got = {t: [] for t in ("/panda/joint_states", "/panda/ee_pose", "/panda/ee_twist")}
        subs = [sdk.ROS2Subscriber(t, TOPICS[t], got[t].append, router_port=router, node_name="sdk_listener")
                for t in got]
        _wait(lambda: all(len(v) >= 20 for v in got.values()), 20, "JointState, PoseStamped, TwistStamped samples")
        js, pose, tw = got["/panda/joint_states"][-1], got["/panda/ee_pose"][-1], got["/panda/ee_twist"][-1]
        assert list(js.name[:7]) == [f"panda_joint{i}" for i in range(1, 8)] and len(js.position) == len(js.name)
        assert pose.header.frame_id == "world" and tw.header.frame_id == "world"
        stamps = [m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for m in got["/panda/ee_pose"][-20:]]
        # about 100 Hz of simulation time: a mean over 20 (a lagging robot's pacer catches up in bursts of
        # 1-tick steps, so a median of a few can be one tick)
        assert np.all(np.diff(stamps) > 0) and 0.004 < np.mean(np.diff(stamps)) < 0.03
        p0 = _position(got)

        # hostile samples on both command keys: dropped, counted, no motion
        with open_session(ZenohOptions(mode="client", connect=[f"tcp/127.0.0.1:{router}"])) as s:
            cmd_vel = rz.data_key(0, "/cmd_vel", ros2.TWIST)
            stamped = rz.data_key(0, "/panda/cmd/ee_velocity", ros2.TWIST_STAMPED)
            att = rz.encode_attachment(1, time.time_ns(), bytes(16))
            fast = ros2.encode(ros2.twist([0.2, 0.0, 0.0], [0.0, 0.0, 0.0]), ros2.TWIST)
            nan = ros2.encode(ros2.twist([float("nan"), 0.0, 0.0], [0.0, 0.0, 0.0]), ros2.TWIST)
            stamped_msg = ros2.encode(ros2.twist_stamped(1.0, "world", [0.2, 0, 0], [0, 0, 0]), ros2.TWIST_STAMPED)
            foreign = ros2.encode(ros2.twist_stamped(1.0, "base_link", [0.2, 0, 0], [0, 0, 0]), ros2.TWIST_STAMPED)
            hostile = [(cmd_vel, b"\x00\x01\x00\x00" + os.urandom(40), att),      # CDR garbage
                       (cmd_vel, fast, None),                                   # no attachment
                       (cmd_vel, fast, att[:20]),                               # truncated attachment
                       (cmd_vel, stamped_msg, att),                             # right key, wrong layout
                       (cmd_vel, nan, att),                                     # non-finite
                       (stamped, fast, att),                                    # wrong layout the other way
                       (stamped, foreign, att)]                                 # another frame
            for _ in range(20):
                for key, payload, a in hostile:
                    s.put(key, payload, attachment=a, congestion_control=zenoh.CongestionControl.BLOCK)
                time.sleep(0.02)
            time.sleep(0.5)
        p1 = _position(got)
        assert np.linalg.norm(p1 - p0) < 5e-4, f"hostile samples moved the arm {1e3 * np.linalg.norm(p1 - p0):.2f} mm"

        # the SDK's own Twist publisher on /cmd_vel (what teleop_twist_keyboard publishes) moves the arm along +x
        teleop = sdk.ROS2Publisher("/cmd_vel", ros2.TWIST, router_port=router, node_name="sdk_teleop")
        V3 = ros2.TYPESTORE.types["geometry_msgs/msg/Vector3"]
        s0 = _stamp(got)
        for _ in range(75):                                  # 1.5 s at 50 Hz
            teleop.publish(linear=V3(x=0.1, y=0.0, z=0.0), angular=V3(x=0.0, y=0.0, z=0.0))
            time.sleep(0.02)
        s1 = _stamp(got)
        time.sleep(0.8)                                      # the held command times out (0.5 s): the arm stops
        p2, s2 = _position(got), _stamp(got)
        d = p2 - p1
        # 0.1 m/s while the Twists come and for the 0.5 s hold after the last one (less the acceleration ramp), in
        # the robot's own time (its pose stamps): a robot that a loaded machine slows moves less per wall second
        sent_for = s1 - s0
        assert 0.5 * 0.1 * sent_for < d[0] < 0.1 * (s2 - s0) + 0.005, f"moved {1e3 * d} mm in {sent_for:.2f} s"
        assert abs(d[1]) < 0.01 and abs(d[2]) < 0.01, f"moved {1e3 * d} mm"
        teleop.close()
        for sub in subs:
            sub.close()
    finally:
        err = _stop(sim)
    stats = json.loads(err.strip().splitlines()[-1])
    assert set(stats["sources"]) == {"ros2:/cmd_vel"}, stats["sources"]
    dropped = stats["dropped"]
    assert dropped.get("attachment", 0) == 40, dropped             # no attachment, truncated: 20 each
    assert dropped.get("malformed", 0) == 80, dropped              # garbage, wrong layout x2, NaN
    assert dropped.get("foreign", 0) == 20, dropped
    assert stats["ros2"]["commands"] == {"cmd_vel": 75}, stats["ros2"]


def _stamp(got) -> float:
    """The robot's clock: the stamp (s) of the newest end-effector pose received."""
    h = got["/panda/ee_pose"][-1].header.stamp
    return h.sec + 1e-9 * h.nanosec


def _position(got):
    p = got["/panda/ee_pose"][-1].pose.position
    return np.array([p.x, p.y, p.z])


def test_an_independent_ros2_peer_is_driven_by_the_policy(sdk, router, reach_model):
    """The SDK plays a ROS 2 robot: its PoseStamped on /arm/ee_pose is answered on /arm/cmd/ee_velocity by a
    bounded TwistStamped along the learned motion, carrying the pose's stamp; hostile poses are dropped and answered by
    nothing but the watchdog's zeros."""
    path, motion = reach_model
    target = np.asarray(motion.target)
    policy = _py("-m", "serve.cli", "start", "--model", str(path), "--robot", "arm", "--ros2",
                 "--connect", f"tcp/127.0.0.1:{router}")
    try:
        cmds = []
        sub = sdk.ROS2Subscriber("/arm/cmd/ee_velocity", ros2.TWIST_STAMPED, cmds.append, router_port=router,
                                 node_name="sdk_arm")
        pub = sdk.ROS2Publisher("/arm/ee_pose", ros2.POSE_STAMPED, router_port=router, node_name="sdk_arm")
        T = ros2.TYPESTORE.types
        x = target + np.array([0.05, -0.04, 0.03])

        def pose(k):
            return dict(header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=100, nanosec=5_000_000 * k),
                                                      frame_id="world"),
                        pose=T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=x[0], y=x[1], z=x[2]),
                                                         orientation=T["geometry_msgs/msg/Quaternion"](x=1.0, y=0.0,
                                                                                                       z=0.0, w=0.0)))
        # serve start checks the model (learn check's fast form) before it subscribes: allow for a loaded machine
        _wait(lambda: pub.pub.matching_status.matching or policy.poll() is not None, 120, "the policy's pose subscription")
        assert policy.poll() is None, policy.stderr.read()
        for k in range(200):
            pub.publish(**pose(k))
            time.sleep(0.005)
        _wait(lambda: len(cmds) >= 150, 10, "the policy's TwistStamped answers")
        # the last answer that moves (on a loaded machine the watchdog's zeros, stamped alike, may follow already)
        answers = [c for c in cmds if c.header.stamp.sec == 100 and
                   (c.twist.linear.x, c.twist.linear.y, c.twist.linear.z) != (0.0, 0.0, 0.0)]
        last = answers[-1]
        v = np.array([last.twist.linear.x, last.twist.linear.y, last.twist.linear.z])
        assert last.header.frame_id == "world" and last.header.stamp.nanosec % 5_000_000 == 0   # the pose's stamp
        assert 0.05 < np.linalg.norm(v) <= 0.25 + 1e-9                    # moving, within the policy's limit
        want = np.asarray(motion.velocity(x))                             # the learned motion's own direction
        assert np.dot(v, want) / (np.linalg.norm(v) * np.linalg.norm(want)) > 0.999

        # hostile poses: garbage CDR, no attachment, NaN, another frame -> dropped; only zero twists follow
        n0 = len(cmds)
        with open_session(ZenohOptions(mode="client", connect=[f"tcp/127.0.0.1:{router}"])) as s:
            key = rz.data_key(0, "/arm/ee_pose", ros2.POSE_STAMPED)
            att = rz.encode_attachment(1, time.time_ns(), bytes(16))
            good = ros2.encode(ros2.pose_stamped(5.0, "world", x, [1, 0, 0, 0]), ros2.POSE_STAMPED)
            bad = [(b"\x00\x01\x00\x00" + os.urandom(60), att), (good, None),
                   (ros2.encode(ros2.pose_stamped(5.0, "world", [np.nan, 0, 0], [1, 0, 0, 0]), ros2.POSE_STAMPED), att),
                   (ros2.encode(ros2.pose_stamped(5.0, "base", x, [1, 0, 0, 0]), ros2.POSE_STAMPED), att)]
            for _ in range(25):
                for payload, a in bad:
                    s.put(key, payload, attachment=a, congestion_control=zenoh.CongestionControl.BLOCK)
                time.sleep(0.02)
            time.sleep(0.3)
            from serve.policy import query_info
            info = query_info(s, "arm")
        after = cmds[n0:]
        # a loaded machine may still deliver late answers to the valid poses (stamped sec 100) after the burst
        # began; none answers a hostile pose (stamped sec 5), and once the watchdog trips only zeros follow
        moves = [(c.twist.linear.x, c.twist.linear.y, c.twist.linear.z) != (0.0, 0.0, 0.0) for c in after]
        assert after and not all(moves), "no zero twist after the hostile poses"
        assert all(c.header.stamp.sec == 100 and c.header.stamp.nanosec < 200 * 5_000_000
                   for c, m in zip(after, moves) if m), "a hostile pose was answered"
        assert not any(moves[moves.index(False):]), "motion after the watchdog's zeros"
        assert info["face"]["kind"] == "ros2" and info["face"]["states"] == "/arm/ee_pose"
        assert info["dropped"]["malformed"] >= 25 and info["dropped"]["attachment"] == 25
        assert info["dropped"]["nonfinite"] >= 25 and info["dropped"]["foreign"] == 25
        # every valid pose was taken: answered, or skipped for a newer one queued behind it (a loaded machine)
        assert info["watchdog_trips"] >= 1 and info["states"] + info["stale_skipped"] >= 150, info
        sub.close()
        pub.close()
    finally:
        err = _stop(policy)
    assert policy.returncode == 0, err
