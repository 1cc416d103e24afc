"""fit(): normalisation, kind, target, frame, metadata and fit metrics on real (short) training."""

import numpy as np
import pytest

from learn.cycles import make_cycle_demos
from learn.data import load_lasa
from learn.demos import DemoError, Demos
from learn.fitting import fit
from learn.train import preset


def _sub(d: Demos, step: int = 10) -> Demos:
    idx = lambda n: np.r_[0:n:step, n - 1]  # noqa: E731
    return Demos(x=[x[idx(len(x))] for x in d.x], t=[t[idx(len(t))] for t in d.t], source=d.source,
                 kind=d.kind, meta=dict(d.meta))


@pytest.fixture(scope="module")
def angle():
    demos = _sub(load_lasa("Angle"))
    return demos, fit(demos, settings=preset("fast", iterations=30), seed=1, progress=False)


def test_discrete_fit_normalisation_and_metadata(angle):
    demos, m = angle
    allx = np.concatenate(demos.x)
    np.testing.assert_allclose(m.target, np.mean([x[-1] for x in demos.x], axis=0))
    assert m.scale == pytest.approx(np.linalg.norm(allx - m.target, axis=1).max())
    md = m.metadata
    assert md["kind"] == "discrete" and md["dims"] == {"task": 2, "world": 2} and md["units"] == "mm"
    assert md["training"]["seed"] == 1 and md["training"]["iterations"] == 30
    assert md["fit"]["train_seconds"] > 0 and np.isfinite(md["fit"]["loss"])
    met = md["metrics"]
    assert met["protocol"] == "lasa-v1" and met["tolerance"] == 1.0
    for key in ("sea", "vrmse", "dtwd", "final_error", "convergence"):
        assert np.isfinite(met[key]), key
    assert md["data"]["n_demos"] == 7 and md["frame"] is None


def test_discrete_fit_is_stable_where_it_matters(angle):
    _, m = angle
    assert np.allclose(m.velocity(m.target), 0.0, atol=1e-9)
    assert m.metadata["metrics"]["convergence"] == 1.0


def test_fit_is_reproducible_with_a_seed():
    demos = _sub(load_lasa("Line"), 25)
    a = fit(demos, settings=preset("fast", iterations=5), seed=3, progress=False, evaluate=False)
    b = fit(demos, settings=preset("fast", iterations=5), seed=3, progress=False, evaluate=False)
    x = np.concatenate(demos.x)
    np.testing.assert_array_equal(a.velocity(x), b.velocity(x))


def test_disagreeing_end_points_warn(capsys):
    t = np.linspace(0, 1, 30)
    xs = [np.stack([1 - t, 1 - t], 1), np.stack([1 - t, 1.3 - t], 1)]     # ends (0, 0) and (0, 0.3)
    d = Demos(x=xs, t=[t, t.copy()], source="ends")
    m = fit(d, settings=preset("fast", iterations=2), progress=False, evaluate=False)
    err = capsys.readouterr().err
    assert "warning: ends: demo end points" in err
    np.testing.assert_allclose(m.target, [0.0, 0.15])


def test_kind_from_demos_and_override():
    demos = make_cycle_demos("ellipse", n_demos=2)
    m = fit(demos, settings=preset("fast", iterations=10), progress=False)
    assert m.kind == "periodic" and m.metadata["units"] == "m"
    np.testing.assert_allclose(m.target, np.concatenate(demos.x).mean(axis=0))
    met = m.metadata["metrics"]
    assert 0 < met["cycle_mean_pct"] < 20 and met["starts"] == 100
    with pytest.raises(DemoError, match="unknown kind"):
        fit(demos, kind="wave")


def test_task_frame_from_metadata_gives_world_velocities():
    d = _sub(load_lasa("Angle"), 50)
    d.x = [x / 1000.0 for x in d.x]                       # metres on a table plane at z = 0.1
    d.meta = {"units": "m", "frame": {"origin": [0.5, 0.0, 0.1], "axes": [[0, 1, 0], [-1, 0, 0]]}}
    m = fit(d, settings=preset("fast", iterations=3), progress=False, evaluate=False)
    assert m.dim == 3 and m.metadata["dims"] == {"task": 2, "world": 3}
    p_world = m.frame.to_world(d.x[0][3])
    v = m.velocity(p_world)
    assert v.shape == (3,) and abs(v[2]) < 1e-12          # in the plane, no normal motion
    off = p_world + [0, 0, 0.01]
    assert m.velocity(off)[2] == pytest.approx(-5.0 * 0.01)   # pulled back onto the task plane
    d.meta["frame"]["axes"] = [[1, 0, 0], [1, 0, 0]]
    with pytest.raises(DemoError, match="not orthonormal"):
        fit(d, settings=preset("fast", iterations=1), progress=False)


def test_metadata_is_strict_json():
    from learn.fitting import jsonable
    assert jsonable({"a": float("nan"), "b": [1.0, float("inf")], "c": np.arange(2)}) == \
        {"a": None, "b": [1.0, None], "c": [0, 1]}
