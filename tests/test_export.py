"""collect export: complete episodes in the task frame, the .npz layout learn reads, and learn fit on the MCAP."""

import json

import numpy as np
import pytest

from collect.export import export_npz, read_recording_demos, recording_to_demos_arrays
from collect.mcap_io import RecordingError, RecordingWriter, RunMetadata
from collect.reader import read_recording
from collect.record import record
from sim.bus.messages import RobotState
from sim.world.tasks import get_task


@pytest.fixture(scope="module")
def lasa_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "angle.mcap"
    record("lasa:Angle", 2, out, seed=0, progress=False)
    return out


def test_demos_are_the_episodes_in_the_task_frame(lasa_run):
    rec = read_recording(lasa_run)
    demos = recording_to_demos_arrays(rec)
    task = get_task("lasa:Angle")
    assert demos.kind == "discrete" and demos.episodes == [0, 1] and len(demos) == 2 and demos.dim == 2
    for x, t, e in zip(demos.x, demos.t, rec.episodes):
        np.testing.assert_allclose(x, task.to_task(e.ee_position), atol=1e-12)   # z = axesᵀ (x − origin)
        assert t[0] == 0.0 and np.all(np.diff(t) > 0)
        # drawn on the table: the end ends at the task's target, in metres
        assert np.linalg.norm(x[-1] - task.to_task(task.target)) < 0.005
    m = demos.meta
    assert m["units"] == "m" and m["task"] == "lasa:Angle" and m["kind"] == "discrete"
    assert m["frame"]["origin"] == task.origin.tolist()
    assert np.allclose(np.asarray(m["frame"]["axes"]), task.axes.T)       # one row per task axis
    assert np.allclose(m["target"], task.to_task(task.target)) and np.allclose(m["target_world"], task.target)
    assert m["plane"] == task.plane


def test_npz_has_the_layout_of_learn_data(lasa_run, tmp_path):
    out = tmp_path / "demos.npz"
    demos = export_npz(lasa_run, out)
    with np.load(out, allow_pickle=False) as z:
        assert sorted(z.files) == ["kind", "meta", "t_0", "t_1", "x_0", "x_1"]
        assert str(z["kind"]) == "discrete"
        assert json.loads(str(z["meta"]))["frame"] == demos.meta["frame"]
        np.testing.assert_array_equal(z["x_1"], demos.x[1])
    from learn.data import load_demos
    from_npz, from_mcap = load_demos(str(out)), load_demos(str(lasa_run))
    for a, b in zip(from_npz.x, from_mcap.x):
        np.testing.assert_array_equal(a, b)
    assert from_mcap.kind == "discrete" and from_mcap.meta["units"] == "m"


def test_aborted_and_unfinished_episodes_are_left_out_and_none_left_is_an_error(tmp_path):
    run = RunMetadata(task="reach", kind="discrete", frame_origin=[0.5, 0, 0.25],
                      frame_axes=[[1, 0, 0], [0, 1, 0], [0, 0, 1]], plane="3-D", target=[0, 0, 0], rate=100.0, seed=0)
    names = [f"panda_joint{i}" for i in range(1, 8)]

    def st(t):
        return RobotState(t=t, seq=0, joint_names=names, q=[0] * 7, dq=[0] * 7, tau=[0] * 7,
                          ee_position=[0.5 + t, 0, 0.25], ee_orientation=[0, 0, 0, 1],
                          ee_linear_velocity=[1, 0, 0], ee_angular_velocity=[0, 0, 0])
    path = tmp_path / "mixed.mcap"
    with RecordingWriter(path, run) as w:
        for i, aborted in enumerate((False, True)):
            w.start_episode(i, i * 1.0)
            for k in range(5):
                w.write("/panda/state", "lfd.RobotState", st(i + 0.01 * k), i + 0.01 * k)
            w.end_episode(i + 0.04, aborted=aborted)
    demos = read_recording_demos(path)
    assert demos.episodes == [0] and demos.x[0].shape == (5, 3)
    np.testing.assert_allclose(demos.x[0][:, 0], 0.01 * np.arange(5))

    only_aborted = tmp_path / "aborted.mcap"
    with RecordingWriter(only_aborted, run) as w:
        w.start_episode(0, 0.0)
        w.write("/panda/state", "lfd.RobotState", st(0.0), 0.0)
        w.end_episode(0.0, aborted=True)
    with pytest.raises(RecordingError, match="aborted.mcap: no complete episode"):
        read_recording_demos(only_aborted)


def test_learn_fit_reads_the_recording_and_learn_check_passes(lasa_run, tmp_path):
    from learn.cli import main as learn
    model = tmp_path / "angle.model"
    assert learn(["fit", str(lasa_run), "-o", str(model), "--iterations", "30", "--no-plot", "-q"]) == 0
    assert learn(["check", str(model), "--samples", "2000"]) == 0
    from learn.store import load_model
    motion = load_model(model)
    assert motion.kind == "discrete" and motion.dim == 3         # served in world coordinates (metres)
    task = get_task("lasa:Angle")
    assert np.linalg.norm(motion.target - task.target) < 0.005
    assert motion.target.shape == (3,)                            # .target is where .velocity works: the world
    assert np.allclose(motion.velocity(motion.target), 0.0, atol=1e-9)
