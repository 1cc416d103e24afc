"""sim.bus.messages: decoding untrusted payloads raises nothing but MessageError, and refuses what it must."""

import json

import pytest

from bench.hostile import BIG_INT, HOSTILE_LEAVES, payloads
from sim.bus.messages import (MAX_CONTAINERS, EpisodeEvent, MessageError, RobotState, StatePose, TwistInFrame,
                              VelocityCommand, WrenchStamped, parse_json)

Z9 = [0.1] * 9
TEMPLATES = {
    RobotState: RobotState(t=1.5, seq=7, joint_names=[f"j{i}" for i in range(9)], q=Z9, dq=Z9, tau=Z9,
                           ee_position=[0.5, 0.0, 0.3], ee_orientation=[1.0, 0.0, 0.0, 0.0],
                           ee_linear_velocity=[0.0] * 3, ee_angular_velocity=[0.0] * 3),
    VelocityCommand: VelocityCommand(t=1.5, seq=7, linear=[0.1, 0.0, 0.0], source="test"),
    WrenchStamped: WrenchStamped(t=1.5, force=[1.0, 2.0, 3.0], label="poke"),
    TwistInFrame: TwistInFrame(t=1.5, linear=[0.1, 0.0, 0.0], angular=[0.0, 0.0, 0.0]),
    EpisodeEvent: EpisodeEvent(t=1.5, episode=2, event="start", task="reach"),
}
MUST_REFUSE_FOR_A_NUMBER = {"huge integer", "5000-digit integer", "1e400", "NaN literal", "Infinity literal",
                            "-Infinity literal", "number as string", "bool", "null", "array", "object"}


@pytest.mark.parametrize("cls", list(TEMPLATES), ids=lambda c: c.SCHEMA_NAME)
def test_every_hostile_payload_is_a_message_error_naming_the_key(cls):
    template = TEMPLATES[cls].to_json()
    decoded = refused = 0
    for name, payload in payloads(template):
        try:
            cls.decode(payload, "robot/key")
            decoded += 1
        except MessageError as e:            # anything else escaping is the defect under test
            refused += 1
            assert str(e).startswith("robot/key: "), (name, str(e)[:200])
            assert "\n" not in str(e) and len(str(e)) < 400, name
    assert refused > 30 and decoded < refused


def test_the_policy_s_view_of_a_state_reads_its_fields_as_the_full_decoder_does():
    """StatePose.decode (the policy's hot path) takes every state RobotState.decode takes, with the same values;
    what only it takes is a state broken in a field a policy does not read (joints, orientation, twist)."""
    template = TEMPLATES[RobotState].to_json()
    read = ("timestamp", "seq", "frame_id", "ee_pose.position")
    only_pose = 0
    for name, payload in payloads(template):
        try:
            full = RobotState.decode(payload, "robot/state")
        except MessageError:
            full = None
        try:
            pose = StatePose.decode(payload, "robot/state")
        except MessageError as e:
            assert full is None, (name, str(e))
            assert str(e).startswith("robot/state: ") and "\n" not in str(e), (name, str(e)[:200])
            continue
        if full is not None:
            assert pose == StatePose(full.t, full.seq, tuple(full.ee_position), full.frame_id), name
        else:
            only_pose += 1
            assert not name.split(" ")[0].startswith(read), name
    assert only_pose > 10                      # the skipped fields are really skipped, not decoded for nothing


@pytest.mark.parametrize("cls", [RobotState, VelocityCommand, WrenchStamped])
def test_numbers_must_be_finite_json_numbers(cls):
    template = TEMPLATES[cls].to_json()
    for name, payload in payloads(template, big=False):
        field, _, what = name.partition(" = ")
        leaf = template
        try:
            for p in field.split("."):
                leaf = leaf[int(p) if p.isdigit() else p]
        except (KeyError, TypeError, IndexError):
            continue
        if type(leaf) is float and what in MUST_REFUSE_FOR_A_NUMBER:
            with pytest.raises(MessageError):
                cls.decode(payload)


def test_size_and_nesting_are_bounded_before_parsing():
    with pytest.raises(MessageError, match="exceeds the 1000-byte cap"):
        parse_json(b"[" + b"0," * 600 + b"0]", "k", max_bytes=1000)
    deep = "[" * (MAX_CONTAINERS + 1) + "]" * (MAX_CONTAINERS + 1)
    with pytest.raises(MessageError, match="nesting bound"):
        parse_json(deep, "k")
    assert parse_json("[" * 10 + "]" * 10, "k") == [[[[[[[[[[]]]]]]]]]]


def test_time_fields_overflow_and_range():
    d = TEMPLATES[VelocityCommand].to_json()
    for sec, nsec in ((BIG_INT, "0"), ("0", "1000000000"), ("-1", "0"), ("4294967296", "0")):
        text = json.dumps(d).replace('"sec": 1', f'"sec": {sec}').replace('"nsec": 500000000', f'"nsec": {nsec}')
        with pytest.raises(MessageError, match="timestamp"):
            VelocityCommand.decode(text.encode())


def test_valid_messages_round_trip():
    for cls, msg in TEMPLATES.items():
        assert cls.decode(msg.encode()) == msg
    assert set(HOSTILE_LEAVES) >= MUST_REFUSE_FOR_A_NUMBER
