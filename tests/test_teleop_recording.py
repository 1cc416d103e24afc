"""What a person's verdicts do to a recording: discard (the open episode, or the last finished one),
read back as ``discarded``, skipped by export and learning, listed by ``collect info`` with the
episode's sources; a free teleoperation (no task) learns towards where its episodes end."""

import numpy as np

from collect.export import recording_to_demos_arrays
from collect.info import info
from collect.mcap_io import RecordingWriter, RunMetadata
from collect.reader import read_recording
from sim.bus.messages import RobotState
from test_schemas_foxglove import validate_recording


def _state(t: float, x: list[float]) -> RobotState:
    return RobotState(t=t, seq=int(t * 100), joint_names=[f"j{i}" for i in range(7)], q=[0.0] * 7, dq=[0.0] * 7,
                      tau=[0.0] * 7, ee_position=x, ee_orientation=[1, 0, 0, 0], ee_linear_velocity=[0, 0, 0],
                      ee_angular_velocity=[0, 0, 0])


def _episode(w: RecordingWriter, index: int, t0: float, start, end, sources: dict) -> None:
    w.start_episode(index, t0)
    for k in range(11):
        x = (np.asarray(start) + (np.asarray(end) - start) * k / 10).tolist()
        w.write("/panda/state", RobotState.SCHEMA_NAME, _state(t0 + 0.01 * k, x), t0 + 0.01 * k)
    w.end_episode(t0 + 0.1, settings={"sources": sources})


def test_discarded_episodes_are_read_back_listed_and_never_learned(tmp_path):
    run = RunMetadata(task="teleop", kind="discrete", frame_origin=[0, 0, 0], frame_axes=[[1, 0, 0], [0, 1, 0], [0, 0, 1]],
                      plane="world", target=[0, 0, 0], rate=100.0, seed=0, source="teleop",
                      extra={"target_declared": False})
    path = tmp_path / "verdicts.mcap"
    with RecordingWriter(path, run) as w:
        _episode(w, 0, 1.0, [0.3, 0.1, 0.3], [0.5, 0.0, 0.25], {"keyboard": 50})
        _episode(w, 1, 2.0, [0.5, 0.0, 0.25], [0.5, 0.2, 0.25], {"foxglove/teleop": 40})
        assert w.discard_episode(2.5) == 1                     # the last finished one
        w.start_episode(2, 3.0)
        w.write("/panda/state", RobotState.SCHEMA_NAME, _state(3.0, [0.5, 0.2, 0.2]), 3.0)
        assert w.discard_episode(3.1, settings={"sources": {"mouse": 3}}) == 2     # the open one
        _episode(w, 3, 4.0, [0.6, 0.1, 0.35], [0.52, 0.0, 0.27], {"mouse": 9})
    validate_recording(path)
    rec = read_recording(path)
    assert [e.status for e in rec.episodes] == ["complete", "discarded", "discarded", "complete"]
    d = info(path)["episodes"]
    assert (d["complete"], d["discarded"]) == (2, 2)
    assert [e["sources"] for e in d["list"]] == [{"keyboard": 50}, {"foxglove/teleop": 40}, {"mouse": 3},
                                                 {"mouse": 9}]
    demos = recording_to_demos_arrays(rec)
    assert demos.episodes == [0, 3] and demos.skipped == {"discarded": [1, 2]}
    assert "skipped 2 discarded episode(s) [1, 2]" in demos.skipped_note()
    assert np.allclose(demos.meta["target"], [0.51, 0.0, 0.26])         # where the person ended them
