"""Every message of a recording is valid under its channel's schema, and foxglove.* under Foxglove's own.

``validate_recording(path)`` is the check every file-writing test uses (``from test_schemas_foxglove
import validate_recording``): each channel's registered schema must be the one of ``sim.bus.messages``
(one schema, one place), every message must validate against it, and every ``foxglove.*`` message
must also validate against Foxglove's published schema in ``tests/foxglove_schemas/``.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import jsonschema
import pytest

from collect.mcap_io import RecordingWriter, RunMetadata, standard_channels
from collect.reader import scan_file
from sim.bus.messages import (
    FOXGLOVE_SCHEMAS,
    LFD_MESSAGES,
    EpisodeEvent,
    RobotState,
    TwistInFrame,
    VelocityCommand,
    WrenchStamped,
    frame_transform,
    frame_transforms,
    joint_states,
    log,
    pose_in_frame,
    schema_of,
)

PUBLISHED_DIR = Path(__file__).parent / "foxglove_schemas"


@lru_cache(maxsize=None)
def published_schemas() -> dict[str, dict]:
    out = {}
    for f in PUBLISHED_DIR.glob("*.json"):
        s = json.loads(f.read_text())
        out[s["title"]] = s
    return out


def _validator(schema: dict) -> jsonschema.protocols.Validator:
    cls = jsonschema.validators.validator_for(schema, default=jsonschema.Draft202012Validator)
    cls.check_schema(schema)
    return cls(schema)


def validate_recording(path: str | Path) -> dict[str, int]:
    """Validate every message of a finished recording; returns message counts per topic."""
    scan = scan_file(path)
    assert scan.complete, f"{path}: not a complete MCAP file ({scan.problem})"
    validators: dict[int, list] = {}
    for cid, ch in scan.channels.items():
        assert ch.message_encoding == "json", f"{ch.topic}: message encoding {ch.message_encoding}"
        schema = scan.schemas[ch.schema_id]
        assert schema.encoding == "jsonschema", f"{ch.topic}: schema encoding {schema.encoding}"
        registered = json.loads(schema.data)
        assert registered == schema_of(schema.name), f"{ch.topic}: schema {schema.name} differs from sim.bus.messages"
        validators[cid] = [(schema.name, _validator(registered))]
        if schema.name.startswith("foxglove."):
            assert schema.name in published_schemas(), f"no published schema for {schema.name}"
            validators[cid].append((schema.name + " (published)", _validator(published_schemas()[schema.name])))
    counts: dict[str, int] = {}
    for m in scan.messages:
        ch = scan.channels[m.channel_id]
        payload = json.loads(m.data)
        for name, v in validators[m.channel_id]:
            err = jsonschema.exceptions.best_match(v.iter_errors(payload))
            assert err is None, f"{ch.topic} at {m.log_time} ns invalid under {name}: {err.message}"
        counts[ch.topic] = counts.get(ch.topic, 0) + 1
    return counts


def one_of_each() -> dict[str, dict]:
    """A sample payload of every schema a recording registers."""
    t = 12.345678901
    names = [f"panda_joint{i}" for i in range(1, 8)]
    state = RobotState(t=t, seq=3, joint_names=names, q=[0.1] * 7, dq=[0.0] * 7, tau=[1.0] * 7,
                       ee_position=[0.5, 0.0, 0.3], ee_orientation=[1, 0, 0, 0],
                       ee_linear_velocity=[0, 0, 0], ee_angular_velocity=[0, 0, 0])
    return {
        "lfd.RobotState": state.to_json(),
        "lfd.VelocityCommand": VelocityCommand(t=t, seq=3, linear=[0.1, 0, 0], source="test").to_json(),
        "lfd.WrenchStamped": WrenchStamped(t=t, force=[0, 20, 0], source="push", label="p0").to_json(),
        "lfd.TwistInFrame": TwistInFrame(t=t, linear=[0, 0, 0], angular=[0, 0, 0]).to_json(),
        "lfd.EpisodeEvent": EpisodeEvent(t=t, episode=0, event="start", task="reach").to_json(),
        "foxglove.JointStates": joint_states(t, names, state.q, state.dq, state.tau),
        "foxglove.PoseInFrame": pose_in_frame(t, [0.5, 0, 0.3], [1, 0, 0, 0]),
        "foxglove.FrameTransforms": frame_transforms([frame_transform(t, "world", "panda_link0", [0, 0, 0],
                                                                      [0, 0, 0, 1])]),
        "foxglove.Log": log(t, "warning", "hello", "test", "x.py", 3),
    }


def test_every_schema_a_recording_registers_has_a_sample_valid_under_it_and_foxglove_publishes_ours():
    samples = one_of_each()
    assert set(samples) == set(standard_channels().values()) == set(LFD_MESSAGES) | set(FOXGLOVE_SCHEMAS)
    for name, payload in samples.items():
        _validator(schema_of(name)).validate(payload)
        if name.startswith("foxglove."):
            _validator(published_schemas()[name]).validate(payload)


def test_validate_recording_accepts_a_good_file_and_catches_a_bad_message(tmp_path):
    run = RunMetadata(task="reach", kind="discrete", frame_origin=[0, 0, 0],
                      frame_axes=[[1, 0, 0], [0, 1, 0], [0, 0, 1]], plane="none", target=[0.5, 0, 0.3],
                      rate=100.0, seed=0)
    good = tmp_path / "good.mcap"
    with RecordingWriter(good, run) as w:
        for topic, schema in standard_channels().items():
            w.write(topic, schema, one_of_each()[schema], 12.3)
    assert set(validate_recording(good)) == set(standard_channels())

    bad = tmp_path / "bad.mcap"
    with RecordingWriter(bad, run) as w:
        broken = log(1.0, "info", "x", "test")
        broken["level"] = 9                      # Foxglove's Log levels are 0..5
        w.write("/log", "foxglove.Log", broken, 1.0)
    with pytest.raises(AssertionError, match="/log .* invalid under foxglove.Log"):
        validate_recording(bad)
