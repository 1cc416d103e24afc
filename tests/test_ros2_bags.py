"""ROS 2 bags out and in (collect.ros2bag): an exported bag is read whole by two independent readers (rosbags'
AnyReader, mcap-ros2-support's decoder); bags written by those libraries themselves, not by us, are learned from
(PoseStamped in a rosbag2 directory, a /tf child frame in a bare .mcap); bad bags are one-line errors."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from collect.cli import main as collect_main
from collect.export import read_recording_demos
from collect.reader import scan_file
from collect.record import record
from collect.ros2bag import BagSelection
from learn.cli import main as learn_main
from learn.data import load_demos, synthetic_reach
from learn.demos import DemoError
from sim.bus import ros2

T = ros2.TYPESTORE.types


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    record("reach", 2, path, seed=1, progress=False)
    return path


@pytest.fixture(scope="module")
def exported(recording, tmp_path_factory):
    out = tmp_path_factory.mktemp("bags") / "run_bag"
    assert collect_main(["export", "--format", "ros2", str(recording), "-o", str(out)]) == 0
    return out


def test_every_message_of_an_exported_bag_is_read_by_rosbags_and_by_mcap_ros2(recording, exported):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader

    scan = scan_file(recording)
    recorded = {}
    for m in scan.messages:
        recorded[scan.topic_of(m)] = recorded.get(scan.topic_of(m), 0) + 1
    by_rosbags, poses = {}, []
    with AnyReader([exported]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            by_rosbags[conn.topic] = by_rosbags.get(conn.topic, 0) + 1
            if conn.topic == "/panda/ee_pose":
                poses.append([msg.pose.position.x, msg.pose.position.y, msg.pose.position.z])
    expected = {t: n for t, n in recorded.items() if t != "/panda/state"}       # RobotState: no ROS 2 type
    assert by_rosbags == expected and "/panda/state" in recorded
    assert types["/panda/joint_states"] == ros2.JOINT_STATE and types["/tf"] == ros2.TF_MESSAGE
    assert types["/panda/ee_pose"] == ros2.POSE_STAMPED and types["/episodes"] == ros2.STRING

    mcaps = list(exported.glob("*.mcap"))
    assert len(mcaps) == 1
    by_mcap_ros2 = {}
    with open(mcaps[0], "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            by_mcap_ros2[channel.topic] = by_mcap_ros2.get(channel.topic, 0) + 1
    assert by_mcap_ros2 == expected

    # the values are the recording's, and the run metadata travels in metadata.yaml
    rec = read_recording_demos(recording)
    world = np.concatenate([rec.x[i] + np.asarray(rec.meta["frame"]["origin"]) for i in range(len(rec.x))])
    poses = np.asarray(poses)
    assert np.min(np.linalg.norm(poses[:, None] - world[None, ::25], axis=2), axis=0).max() < 1e-9
    meta = yaml.safe_load((exported / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert json.loads(meta["custom_data"]["lfd.run"])["task"] == "reach"


def test_our_exported_bag_learns_like_the_recording(recording, exported):
    from_bag, from_mcap = load_demos(str(exported)), load_demos(str(recording))
    assert len(from_bag) == len(from_mcap) == 2 and from_bag.meta["target"] == from_mcap.meta["target"]
    assert from_bag.meta["frame"] == from_mcap.meta["frame"] and from_bag.kind == "discrete"
    for a, b, ta, tb in zip(from_bag.x, from_mcap.x, from_bag.t, from_mcap.t):
        assert a.shape == b.shape and np.allclose(a, b, atol=1e-9) and np.allclose(ta, tb)


def _reaches():
    """Three minimum-jerk reaches to (0.45, 0.1, 0.35) m at 50 Hz, 2 s apart (a pause between demos)."""
    target = np.array([0.45, 0.1, 0.35])
    demos = synthetic_reach(target, n_demos=3, samples=100)
    samples, t0 = [], 10.0
    for x, t in zip(demos.x, demos.t):
        samples += [(t0 + ti, xi) for ti, xi in zip(t, x)]
        t0 += t[-1] + 2.0
    return target, samples


def _pose(t, x, frame="base_link"):
    sec = int(t)
    return T[ros2.POSE_STAMPED](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t - sec) * 1e9))),
                                        frame_id=frame),
        pose=T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=float(x[0]), y=float(x[1]), z=float(x[2])),
                                         orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)))


def _rosbags_bag(path, samples, storage="sqlite3", garbage_at=None, second_pose=False):
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
    with Writer(path, version=8, storage_plugin=plugin) as w:
        pose = w.add_connection("/arm/tool_pose", ros2.POSE_STAMPED, typestore=ros2.TYPESTORE)
        js = w.add_connection("/arm/joint_states", ros2.JOINT_STATE, typestore=ros2.TYPESTORE)
        other = w.add_connection("/arm/other_pose", ros2.POSE_STAMPED, typestore=ros2.TYPESTORE) if second_pose else None
        for i, (t, x) in enumerate(samples):
            ns = int(t * 1e9) + 3_000_000                    # received 3 ms after the stamp
            raw = ros2.encode(_pose(t, x), ros2.POSE_STAMPED)
            w.write(pose, ns, b"\x00\x01\x00\x00garbage" if i == garbage_at else raw)
            w.write(js, ns, ros2.encode(ros2.joint_state(t, ["j1"], [0.0], [0.0], [0.0]), ros2.JOINT_STATE))
            if other is not None:
                w.write(other, ns, raw)


def test_a_bag_written_by_rosbags_is_learned_and_the_model_passes_learn_check(tmp_path, capsys):
    target, samples = _reaches()
    bag = tmp_path / "teach_bag"
    _rosbags_bag(bag, samples)
    demos = load_demos(str(bag), bag=BagSelection(topic="/arm/tool_pose"))
    assert len(demos) == 3 and demos.dim == 3 and demos.meta["ros2"]["frame_id"] == "base_link"
    assert all(abs(t[-1] - 2.0) < 1e-6 for t in demos.t)                        # cut at the 2 s pauses
    model = tmp_path / "tool.lfd"
    assert learn_main(["fit", str(bag), "--topic", "/arm/tool_pose", "-o", str(model), "--iterations", "40",
                       "-q", "--no-plot"]) == 0
    assert learn_main(["check", str(model)]) == 0, capsys.readouterr().out
    from learn import load_model
    assert np.linalg.norm(np.asarray(load_model(model).target) - target) < 1e-6   # the demos' common end point


def test_a_directory_of_bags_is_one_demonstration_per_bag_and_gaps_can_be_ignored(tmp_path):
    target, samples = _reaches()
    per_demo = len(samples) // 3
    for k in range(3):                                   # three bags of one reach each, MCAP and SQLite storage
        _rosbags_bag(tmp_path / "teach" / f"rosbag2_{k}", samples[k * per_demo:(k + 1) * per_demo],
                     storage="mcap" if k % 2 else "sqlite3")
    demos = load_demos(str(tmp_path / "teach"), bag=BagSelection(topic="/arm/tool_pose"))
    assert len(demos) == 3 and [len(x) for x in demos.x] == [per_demo] * 3
    assert np.allclose(demos.x[1][0], samples[per_demo][1]) and len(demos.meta["ros2"]["bags"]) == 3
    one = load_demos(str(tmp_path / "teach" / "rosbag2_0"), bag=BagSelection(topic="/arm/tool_pose", gap=0))
    assert len(one) == 1
    whole = tmp_path / "whole"
    _rosbags_bag(whole, samples)
    assert len(load_demos(str(whole), bag=BagSelection(topic="/arm/tool_pose", gap=0))) == 1   # pauses kept in


def test_a_tf_child_frame_in_a_bare_mcap_written_by_mcap_ros2(tmp_path):
    """world -> base (0.1 m along x, turned 90° about z) -> tool (moving): the tool's path in world, cut by an
    episodes topic; /tf_static carries the base."""
    from mcap_ros2.writer import Writer

    path = tmp_path / "tf.mcap"
    s = math.sqrt(0.5)
    tf_schema = None
    truth = []
    with open(path, "wb") as f:
        w = Writer(f)
        tf_schema = w.register_msgdef(ros2.TF_MESSAGE, ros2.msgdef(ros2.TF_MESSAGE))
        str_schema = w.register_msgdef(ros2.STRING, ros2.msgdef(ros2.STRING))
        ts_schema = w.register_msgdef(ros2.TRANSFORM_STAMPED, ros2.msgdef(ros2.TRANSFORM_STAMPED))

        def tr(t, parent, child, p, q):
            sec = int(t)
            return {"header": {"stamp": {"sec": sec, "nanosec": int(round((t - sec) * 1e9))}, "frame_id": parent},
                    "child_frame_id": child, "transform": {"translation": dict(zip("xyz", p)),
                                                          "rotation": dict(zip("xyzw", q))}}

        w.write_message("/tf_static", tf_schema, {"transforms": [tr(0.0, "world", "base", (0.1, 0, 0), (0, 0, s, s))]},
                        log_time=0)
        k = 0
        for episode in range(2):
            t_start = 1.0 + 3.0 * episode
            w.write_message("/episodes", str_schema, {"data": "start"}, log_time=int(t_start * 1e9))
            for i in range(50):
                t = t_start + 0.01 * (i + 1)
                p = (0.2 + 0.002 * i, 0.05 * episode, 0.3)            # in base
                truth.append((episode, (0.1 - p[1], p[0], p[2])))     # base x -> world y, base y -> world -x
                w.write_message("/tf", tf_schema, {"transforms": [tr(t, "base", "tool", p, (0, 0, 0, 1))]},
                                log_time=int(t * 1e9))
                w.write_message("/tool_in_base", ts_schema, tr(t, "base", "tool", p, (0, 0, 0, 1)),
                                log_time=int(t * 1e9))
                k += 1
            w.write_message("/episodes", str_schema, {"data": "end"}, log_time=int((t_start + 0.6) * 1e9))
        w.finish()
    demos = load_demos(str(path), bag=BagSelection(topic="/tf", child_frame="tool"))
    assert len(demos) == 2 and demos.meta["ros2"]["frame_id"] == "world"
    for e in range(2):
        want = np.array([p for ep, p in truth if ep == e])
        assert np.allclose(demos.x[e], want, atol=1e-9)
    stamped = load_demos(str(path), bag=BagSelection(topic="/tool_in_base"))      # TransformStamped: its translation
    assert len(stamped) == 2 and stamped.meta["ros2"]["frame_id"] == "base"
    assert np.allclose(stamped.x[1][0], [0.2, 0.05, 0.3])
    with pytest.raises(DemoError, match="--child-frame"):
        load_demos(str(path), bag=BagSelection(topic="/tf"))


def test_bad_bags_are_one_line_errors(tmp_path, exported, capsys):
    target, samples = _reaches()
    garbage = tmp_path / "garbage_bag"
    _rosbags_bag(garbage, samples[:50], storage="mcap", garbage_at=20)
    bad_yaml = tmp_path / "bad_yaml"
    bad_yaml.mkdir()
    (bad_yaml / "metadata.yaml").write_text("rosbag2_bagfile_information: [1, 2\n")
    two = tmp_path / "two_poses"
    _rosbags_bag(two, samples[:50], second_pose=True)
    empty = tmp_path / "empty"
    empty.mkdir()
    mcap = next(exported.glob("*.mcap"))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    cases = {
        "garbage CDR": ([str(garbage), "--topic", "/arm/tool_pose"], "not a valid CDR"),
        "bad metadata.yaml": ([str(bad_yaml)], "not a readable ROS 2 bag"),
        "empty directory": ([str(empty)], "neither a rosbag2 directory (no metadata.yaml) nor one holding bags"),
        "truncated mcap": ([str(cut), "--topic", "/panda/ee_pose"], "not a readable ROS 2 bag"),
        "no such topic": ([str(exported), "--topic", "/nope"], "no topic /nope (topics with positions: /panda/ee_pose"),
        "two pose topics, none chosen": ([str(two)], "which topic? pass --topic (topics with positions: "
                                                  "/arm/other_pose (PoseStamped), /arm/tool_pose (PoseStamped))"),
        "wrong type": ([str(exported), "--topic", "/panda/joint_states"], "is sensor_msgs/msg/JointState"),
        "bad gap": ([str(exported), "--gap", "-1"], "--gap must be >= 0"),
    }
    for name, (args, expected) in cases.items():
        code = learn_main(["fit", *args, "-o", str(tmp_path / "m.lfd"), "-q", "--no-plot"])
        err = capsys.readouterr().err.strip()
        assert code == 2, (name, err)
        assert len(err.splitlines()) == 1 and "Traceback" not in err and expected in err, (name, err)
    assert not Path(tmp_path / "m.lfd").exists()
    code = collect_main(["export", "--format", "ros2", str(mcap.with_suffix(".nope")), "-o", str(tmp_path / "x")])
    assert code == 2 and len(capsys.readouterr().err.strip().splitlines()) == 1
    code = collect_main(["export", "--format", "ros2", str(cut), "-o", str(tmp_path / "x")])
    assert code == 2 and "truncated" in capsys.readouterr().err
