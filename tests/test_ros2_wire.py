"""sim.bus.rmw_zenoh and sim.bus.ros2: the wire layout pinned to rmw_zenoh's own sources and to bytes a real rmw_zenoh
sent, and CDR decoding that refuses hostile payloads with its own error only.

Pinned constants: the type hashes of INTEROP.md and of rmw_zenoh's docs/design.md example (String), the rest
as published by rosidl for Jazzy (identical across the third-party tables that quote them); tokens, attachment,
GID and payload of ROS 2 Jazzy's demo talker (rmw_zenoh_cpp 0.2.13, domain 87), a public capture."""

import math
import re

import numpy as np
import pytest

from bench.hostile import generic
from sim.bus import rmw_zenoh as rz
from sim.bus import ros2
from sim.bus.messages import MessageError

HASHES = {
    "geometry_msgs/msg/TwistStamped": "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64",
    "sensor_msgs/msg/JointState": "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
    "geometry_msgs/msg/WrenchStamped": "RIHS01_8dc3deaf06b2ab281f9f9a742a8961c328ca7cec16e3fd6586d3a5c83fa78f77",
    "std_msgs/msg/String": "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
    "geometry_msgs/msg/PoseStamped": "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8",
    "geometry_msgs/msg/Twist": "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
    "tf2_msgs/msg/TFMessage": "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
    "geometry_msgs/msg/TransformStamped": "RIHS01_0a241f87d04668d94099cbb5ba11691d5ad32c2f29682e4eb5653424bd275206",
    "rcl_interfaces/msg/Log": "RIHS01_e28ce254ca8abc06abf92773b74602cdbf116ed34fbaf294fb9f81da9f318eac",
}
ZID = "78cf7f7f723020cd89f943acf3eb2710"
TALKER_NODE = f"@ros2_lv/87/{ZID}/0/0/NN/%/%/talker"
TALKER_CHATTER = (f"@ros2_lv/87/{ZID}/0/11/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
                  "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,")
LISTENER_CHATTER = ("@ros2_lv/87/f54a4cdf922715d7d8be8d57bc314b9b/0/11/MS/%/%/listener/%chatter/std_msgs::msg::dds_::"
                    "String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,10:,:,:,,")
CHATTER_KEY = "87/chatter/std_msgs::msg::dds_::String_/" + HASHES["std_msgs/msg/String"]
CHATTER_ATTACHMENT = bytes.fromhex("0300000000000000dca5f02d39ace8181031b1bb10e2fda68e3b7018e216540748")
CHATTER_PAYLOAD = bytes.fromhex("000100000f00000048656c6c6f20576f726c643a203300")   # "Hello World: 3"


def test_type_hashes_and_names_are_rmw_zenohs():
    for typename, h in HASHES.items():
        assert ros2.type_hash(typename) == h, typename
    assert ros2.dds_name("tf2_msgs/msg/TFMessage") == "tf2_msgs::msg::dds_::TFMessage_"
    assert rz.data_key(87, "/chatter", "std_msgs/msg/String") == CHATTER_KEY
    assert rz.data_key(0, "/panda/cmd/ee_velocity/", "geometry_msgs/msg/TwistStamped") == (
        "0/panda/cmd/ee_velocity/geometry_msgs::msg::dds_::TwistStamped_/" + HASHES["geometry_msgs/msg/TwistStamped"])


def test_tokens_qos_and_gid_are_those_of_a_real_talker_and_listener():
    assert rz.node_token(87, ZID, 0, "/", "talker") == TALKER_NODE
    assert rz.endpoint_token(87, ZID, 0, 11, rz.PUBLISHER, "/", "talker", "/chatter", "std_msgs/msg/String",
                             rz.Qos(depth=7)) == TALKER_CHATTER
    assert rz.endpoint_token(87, "f54a4cdf922715d7d8be8d57bc314b9b", 0, 11, rz.SUBSCRIPTION, "/", "listener",
                             "/chatter", "std_msgs/msg/String", rz.Qos()) == LISTENER_CHATTER
    assert rz.Qos(reliability=rz.BEST_EFFORT, depth=5).key() == "2::,5:,:,:,,"
    assert rz.Qos(durability=rz.TRANSIENT_LOCAL, depth=1).key() == ":1:,1:,:,:,,"      # /tf_static's
    assert rz.Qos(depth=42).key() == "::,:,:,:,,"                                      # rmw_zenoh's default
    # the GID in the talker's attachment is XXH3-128 of its publisher token
    assert rz.gid_of(TALKER_CHATTER) == CHATTER_ATTACHMENT[17:]


def test_attachment_round_trips_the_captured_bytes_and_refuses_other_layouts():
    a = rz.decode_attachment(CHATTER_ATTACHMENT, "k")
    assert a.sequence == 3 and a.timestamp_ns > 1_700_000_000 * 10**9 and len(a.gid) == 16
    assert rz.encode_attachment(a.sequence, a.timestamp_ns, a.gid) == CHATTER_ATTACHMENT
    assert len(rz.encode_attachment(1, 0, bytes(16))) == rz.ATTACHMENT_BYTES == 33
    bad = [None, b"", CHATTER_ATTACHMENT[:-1], CHATTER_ATTACHMENT + b"\0",
           CHATTER_ATTACHMENT[:16] + b"\x0f" + CHATTER_ATTACHMENT[17:],      # gid length 15
           CHATTER_ATTACHMENT[:16] + b"\x80" + CHATTER_ATTACHMENT[17:],      # an unfinished LEB128 length
           b'{"seq": 1, "ts": 2, "gid": "x"}'.ljust(33)]
    for raw in bad:
        with pytest.raises(rz.AttachmentError) as e:
            rz.decode_attachment(raw, "0/cmd_vel")
        assert e.value.reason == "attachment" and "0/cmd_vel" in str(e.value)


def test_cdr_is_rosbags_and_decodes_the_captured_payload():
    assert ros2.decode(CHATTER_PAYLOAD, ros2.STRING, "k").data == "Hello World: 3"
    assert ros2.encode(ros2.string("Hello World: 3"), ros2.STRING) == CHATTER_PAYLOAD
    pose = ros2.pose_stamped(12.345678901, "world", [0.5, -0.1, 0.3], [1.0, 0.0, 0.0, 0.0])
    raw = ros2.encode(pose, ros2.POSE_STAMPED)
    assert raw[:4] == b"\x00\x01\x00\x00"                      # CDR little endian, encapsulation header
    back = ros2.decode(raw, ros2.POSE_STAMPED, "k")
    assert ros2.stamp_key(back.header.stamp) == (12, 345678901) and back.header.frame_id == "world"
    assert ros2.vec3(back.pose.position, "p") == [0.5, -0.1, 0.3]


def test_hostile_cdr_raises_only_its_own_error():
    """Garbage, truncations, the right key with the wrong layout, oversize: Ros2MessageError, nothing else."""
    twist = ros2.encode(ros2.twist([0.1, 0, 0], [0, 0, 0.5]), ros2.TWIST)
    stamped = ros2.encode(ros2.twist_stamped(1.0, "world", [0.1, 0, 0], [0, 0, 0]), ros2.TWIST_STAMPED)
    tf = ros2.encode(ros2.tf_message([ros2.transform_stamped(1.0, "world", "ee", [0, 0, 0], [0, 0, 0, 1])]),
                     ros2.TF_MESSAGE)
    crafted = [("truncated twist", twist[:30], ros2.TWIST), ("twist + junk", twist + b"\x01" * 16, ros2.TWIST),
               ("a TwistStamped on a Twist key", stamped, ros2.TWIST),
               ("a Twist on a TwistStamped key", twist, ros2.TWIST_STAMPED),
               ("big endian garbage", b"\x00\x00\x00\x00" + b"\xff" * 40, ros2.TWIST_STAMPED),
               ("TF with a huge sequence count", tf[:4] + b"\xff\xff\xff\x7f" + tf[8:], ros2.TF_MESSAGE),
               ("string length past the end", CHATTER_PAYLOAD[:4] + b"\xff\xff\x00\x00" + CHATTER_PAYLOAD[8:],
                ros2.STRING)]
    for name, payload, typename in crafted:
        with pytest.raises(ros2.Ros2MessageError):
            ros2.decode(payload, typename, "k")
    refused = 0
    cases = list(generic(big=False)) + [(n, p) for n, p, _ in crafted]
    types = (ros2.TWIST, ros2.TWIST_STAMPED, ros2.POSE_STAMPED, ros2.TF_MESSAGE, ros2.STRING)
    for name, payload in cases:
        for typename in types:
            try:
                ros2.decode(payload, typename, "0/cmd_vel")
            except ros2.Ros2MessageError as e:           # anything else fails the test
                assert str(e).startswith("0/cmd_vel: ") and "\n" not in str(e)
                refused += 1
    assert refused >= len(types) * len(cases) - 12    # a few byte strings do parse (e.g. as a short String)
    with pytest.raises(ros2.Ros2MessageError, match="exceeds"):
        ros2.decode(twist, ros2.TWIST, "k", max_bytes=10)


def test_readers_refuse_values_that_must_not_move_an_arm():
    T = ros2.TYPESTORE.types
    for bad in (math.nan, math.inf, -math.inf, 1e300):
        v = T["geometry_msgs/msg/Vector3"](x=0.1, y=bad, z=0.0)
        with pytest.raises(MessageError, match="linear.y"):
            ros2.vec3(v, "linear")
    with pytest.raises(ros2.Ros2MessageError, match="not a time"):
        ros2.seconds(T["builtin_interfaces/msg/Time"](sec=-1, nanosec=0), "stamp")
    with pytest.raises(ros2.Ros2MessageError, match="not a time"):
        ros2.seconds(T["builtin_interfaces/msg/Time"](sec=1, nanosec=1_000_000_000), "stamp")
    assert ros2.seconds(T["builtin_interfaces/msg/Time"](sec=3, nanosec=500_000_000), "s") == 3.5


def test_names_and_domains_rmw_zenoh_cannot_carry_are_refused(monkeypatch):
    for bad in ("panda/ee_pose", "/panda//x", "/3d/x", "/a b", "/", "/a/"):
        with pytest.raises(rz.Ros2SetupError):
            rz.check_topic(bad)
    rz.check_topic("/panda/cmd/ee_velocity")
    monkeypatch.setenv("ROS_DOMAIN_ID", "42")
    assert rz.domain_id(None) == 42 and rz.domain_id("7") == 7
    for bad in ("-1", "233", "x"):
        with pytest.raises(rz.Ros2SetupError):
            rz.domain_id(bad)
    assert np.isfinite(ros2.MAX_ABS)


def test_ros2_names_follow_rmws_rules_with_a_one_line_error_naming_the_name():
    """rmw_validate_full_topic_name / rmw_validate_node_name: ASCII letters, digits and '_' (no locale: Python's
    Unicode isalnum would pass 'ö' and '²'), no token starting with a digit, topics ≤ 247 and node names ≤ 255
    characters. A name rcl refuses is an endpoint no ROS node can ever match: refused here, loudly."""
    bad_topics = {"/arm/pöse": "'ö' at 6", "/x²": "'²' at 2", "/" + "a" * 300: "at most 247 characters, not 301",
                  "/a/1b": "starts with a digit (at 3)", "/a-b": "'-' at 2", "/a/~b": "'~' at 3", "": "empty"}
    for name, why in bad_topics.items():
        with pytest.raises(rz.Ros2SetupError) as e:
            rz.check_topic(name)
        msg = str(e.value)
        assert why in msg and "\n" not in msg and len(msg) < 200, msg
        assert (name[:40] if len(name) > 60 else name) in msg
    assert rz.check_topic("/" + "a" * 246) and rz.check_topic("/_private/x9")
    bad_nodes = {"pöse": "'ö' at 1", "9lives": "start with a digit", "a" * 300: "at most 255 characters, not 300",
                 "ns/node": "'/' at 2", "": "empty"}
    for name, why in bad_nodes.items():
        with pytest.raises(rz.Ros2SetupError, match=re.escape(why)):
            rz.check_node_name(name)
    assert rz.check_node_name("a" * 255) and rz.check_node_name("_hidden_node")
    with pytest.raises(rz.Ros2SetupError, match="namespace"):
        rz.check_namespace("/lab/")
    assert rz.check_namespace("/") == "/" and rz.check_namespace("/lab") == "/lab"


def test_a_bad_ros2_name_on_the_command_line_is_one_line_and_exit_2():
    import subprocess
    import sys

    for argv in (["sim.cli", "run", "--ros2", "--ros-node", "pöse", "--duration", "0.1"],
                 ["sim.cli", "run", "--ros2", "--robot", "x²", "--duration", "0.1", "--listen", "tcp/127.0.0.1:0",
                  "--connect", "tcp/127.0.0.1:1"]):
        r = subprocess.run([sys.executable, "-m", *argv], capture_output=True, text=True, timeout=120)
        errors = [ln for ln in r.stderr.splitlines() if "error" in ln]
        assert r.returncode == 2 and len(errors) == 1 and "Traceback" not in r.stderr, r.stderr
        assert "ROS 2" in errors[0] and ("pöse" in errors[0] or "x²" in errors[0]), errors


def test_fixed_layouts_write_rosbags_bytes_and_read_what_rosbags_reads():
    """The hot messages' fixed CDR layouts against rosbags (an independent CDR implementation): the same
    bytes for any values, frame ids and joint names (the alignment depends on their lengths), and the same
    values read back; the attachment against zenoh-ext's own serializer."""
    import zenoh.ext as zext

    T = ros2.TYPESTORE.types
    rng = np.random.default_rng(0)

    def header(sec, nsec, frame):
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame)

    def vec(v):
        return T["geometry_msgs/msg/Vector3"](x=v[0], y=v[1], z=v[2])

    for frame in ("", "w", "world", "abcdefg", "panda_link0", "ümlaut"):
        sec, nsec = int(rng.integers(0, 2**31)), int(rng.integers(0, 10**9))
        v = rng.normal(size=7).tolist()
        pose = T[ros2.POSE_STAMPED](header=header(sec, nsec, frame), pose=T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=v[0], y=v[1], z=v[2]),
            orientation=T["geometry_msgs/msg/Quaternion"](x=v[3], y=v[4], z=v[5], w=v[6])))
        raw = ros2.encode(pose, ros2.POSE_STAMPED)
        assert ros2.StampedCdr(7, frame).encode(sec, nsec, v) == raw
        assert ros2.read_stamped(raw, 7, ros2.POSE_STAMPED, "k") == ((sec, nsec), frame, tuple(v))
        big = bytes(ros2.TYPESTORE.serialize_cdr(pose, ros2.POSE_STAMPED, little_endian=False))
        assert ros2.read_stamped(big, 7, ros2.POSE_STAMPED, "k") == ((sec, nsec), frame, tuple(v))
        tw = T[ros2.TWIST_STAMPED](header=header(sec, nsec, frame), twist=T[ros2.TWIST](linear=vec(v), angular=vec(v[3:])))
        assert ros2.StampedCdr(6, frame).encode(sec, nsec, v[:6]) == ros2.encode(tw, ros2.TWIST_STAMPED)
        wr = T[ros2.WRENCH_STAMPED](header=header(sec, nsec, frame), wrench=T["geometry_msgs/msg/Wrench"](
            force=vec(v), torque=vec(v[3:])))
        assert ros2.StampedCdr(6, frame).encode(sec, nsec, v[:6]) == ros2.encode(wr, ros2.WRENCH_STAMPED)
        tf = ros2.tf_message([T[ros2.TRANSFORM_STAMPED](header=header(sec, nsec, frame), child_frame_id=frame + "_c",
                                                        transform=T["geometry_msgs/msg/Transform"](
                                                            translation=vec(v), rotation=pose.pose.orientation))])
        assert ros2.TransformCdr(frame, frame + "_c").encode(sec, nsec, v[:3], v[3:]) == ros2.encode(tf, ros2.TF_MESSAGE)
        for names in (["a"], [f"panda_joint{i}" for i in range(1, 8)], ["ab", "c", "defgh"]):
            q, dq, tau = (rng.normal(size=len(names)).tolist() for _ in range(3))
            js = ros2.joint_state(0.0, names, q, dq, tau, frame)
            js.header = header(sec, nsec, frame)
            assert ros2.JointStateCdr(names, frame).encode(sec, nsec, q, dq, tau) == ros2.encode(js, ros2.JOINT_STATE)
        clock = T[ros2.CLOCK](clock=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec))
        assert ros2.clock_cdr(sec, nsec) == ros2.encode(clock, ros2.CLOCK)
    twist = ros2.encode(ros2.twist([0.1, 0.2, 0.3], [0.4, 0.5, 0.6]), ros2.TWIST)
    assert ros2.read_doubles(twist, 6, ros2.TWIST, "k") == (0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
    for seq, ts in ((1, 0), (2**62, 1_700_000_000_123_456_789), (-5, -1)):
        gid = rng.bytes(16)
        raw = zext.z_serialize((zext.Int64(seq), zext.Int64(ts), gid)).to_bytes()
        assert rz.encode_attachment(seq, ts, gid) == raw
        assert rz.decode_attachment(raw, "k") == rz.Attachment(seq, ts, gid)


def test_fixed_layout_readers_refuse_hostile_cdr_with_their_own_error_only():
    """Every hostile payload, truncation and padding of a valid pose: Ros2MessageError or the values rosbags
    reads; NaN, huge values and negative stamps refused like the object readers do."""
    good = ros2.encode(ros2.pose_stamped(5.0, "world", [0.5, 0.0, 0.3], [1, 0, 0, 0]), ros2.POSE_STAMPED)
    cases = [p for _, p in generic(big=False)]
    cases += [good[:k] for k in range(len(good))] + [good + b"\0" * k for k in range(1, 12)]
    cases += [good[:12] + b"\xff\xff\xff\xff" + good[16:], good[:12] + b"\0\0\0\0" + good[16:],
              good[:21] + b"x" + good[22:],                   # no NUL at the end of the frame id
              good[:16] + b"\xff\xfe" + good[18:]]            # not UTF-8
    for payload in cases:
        try:
            ours = ros2.read_stamped(payload, 7, ros2.POSE_STAMPED, "0/pose")
        except ros2.Ros2MessageError as e:                   # anything else fails the test
            assert str(e).startswith("0/pose: ") and "\n" not in str(e)
            continue
        theirs = ros2.decode(payload, ros2.POSE_STAMPED, "k")    # what we accept, rosbags reads the same
        assert ours[1] == theirs.header.frame_id and ours[2][:3] == tuple(ros2.vec3(theirs.pose.position, "p"))
    for bad in ([math.nan, 0, 0.3], [0.5, math.inf, 0.3], [1e300, 0, 0]):
        raw = ros2.encode(ros2.pose_stamped(5.0, "world", bad, [1, 0, 0, 0]), ros2.POSE_STAMPED)
        with pytest.raises(ros2.Ros2MessageError, match="non-finite or out-of-range"):
            ros2.read_stamped(raw, 7, ros2.POSE_STAMPED, "k")
    negative = ros2.StampedCdr(7, "world").encode(-1, 0, [0.0] * 7)
    with pytest.raises(ros2.Ros2MessageError, match="not a time"):
        ros2.read_stamped(negative, 7, ros2.POSE_STAMPED, "k")
    with pytest.raises(ros2.Ros2MessageError, match="exceeds"):
        ros2.read_stamped(good, 7, ros2.POSE_STAMPED, "k", max_bytes=10)
